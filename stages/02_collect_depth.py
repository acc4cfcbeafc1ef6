"""Stage 02: roll out the trained policy with the under-base depth camera -> the depth / height-map dataset.

Paper Sec. III-E and IV-B-2: 100 parallel envs over all terrain types and levels with random commands, a
virtual downward depth camera under the base, frames recorded at 10 Hz (every 5th 50 Hz control step):
base pose, depth image, raw height map (+ the paper's extra "sensor artifacts and calibration errors"
noise) and its mask, ground-truth height map, terrain type and level, command; 10,000 frames.

Inputs:  ``--policies-dir`` (stage 01's ``policies/``; ``--policy-method`` picks the folder). Without it the
         stage fails, unless ``--zero-actions`` (development only: the robot just holds its default pose).
Outputs (under ``--out-dir``):
  ``dataset/depth.mcap``        frames, one typed JSON-schema channel per stream (``gaphl.dataset``)
  ``dataset/splits.json``       train/val/test episode ids and frame counts (split by episode)
  ``dataset/checksums.json``    sha256 of depth.mcap (``gaphl.dataset.load_dataset_dir`` verifies it)
  ``dataset/depth_frames.png``  depth / raw map / ground truth on stairs, a gap, side-on stairs + random frames
  ``config.json``, ``metrics.json`` (frames, throughput, raw-map coverage and error)

Every env spawns on a random (type, level) tile (curriculum off, levels uniform over all 10) at a random point
within ``--spawn-xy-range-m`` of its centre; every
``--reset-every-steps`` control steps all envs respawn on new random tiles, so 100 envs see ~2 tiles each per
10k frames. A new episode id starts at every respawn and at every fall (the env's auto-reset).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib
import numpy as np
import tyro

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from mujoco import mjx  # noqa: E402

from gaphl import camera, checkpoint, dataset, grid, recipes, terrain  # noqa: E402
from gaphl.cli import to_jsonable  # noqa: E402
from gaphl.env import GaphlEnv  # noqa: E402

_CAM = camera.CameraConfig()
_NOISE = camera.DepthNoiseConfig()
_AUG = camera.HeightmapAugmentConfig()


@dataclasses.dataclass(frozen=True)
class Args:
    out_dir: Path
    """Output folder (the runner's temp dir)."""
    policies_dir: Path | None = None
    """Stage 01's ``policies/`` folder (the runner passes it)."""
    policy_method: str = "sts"
    """Which policy folder under ``policies_dir`` to roll out."""
    actor: str = "teacher"
    """'teacher' (privileged, ground-truth heights: the best walker in sim) or 'student'."""
    zero_actions: bool = False
    """Development only: roll out zero actions (default pose) instead of a policy."""
    seed: int = 0
    """RNG seed (terrains, commands, noise)."""
    num_envs: int = 100
    """Parallel environments (paper: 100)."""
    num_frames: int = 10_000
    """Frames to record (paper: 10,000)."""
    record_every_steps: int = 5
    """Control steps between frames: 5 x 20 ms = 10 Hz (paper)."""
    reset_every_steps: int = 250
    """Control steps after which all envs respawn on new random tiles (0: never)."""
    spawn_xy_range_m: float = 2.0
    """Spawn x, y uniform in +-this around the tile centre (the env trains with +-0.25 m, on the flat spawn
    platform of most types: 1.25 m half-width for stairs, 1.0 m for gaps). +-2 m puts the 1.2 x 0.8 m map over
    risers, gap edges and stones even for a policy that walks little; a spawn over a gap falls and respawns."""
    camera_width_px: int = _CAM.width_px
    """Depth image columns (along base x, 2.0 m footprint)."""
    camera_height_px: int = _CAM.height_px
    """Depth image rows (along base y, 1.0 m footprint)."""
    min_depth_m: float = _CAM.min_depth_m
    """Closer returns are invalid (0)."""
    max_depth_m: float = _CAM.max_depth_m
    """Farther returns are invalid (0)."""
    noise_sigma_base_m: float = _NOISE.sigma_base_m
    """Depth noise std, constant part."""
    noise_sigma_linear: float = _NOISE.sigma_linear
    """Depth noise std per metre of depth."""
    noise_sigma_quadratic_per_m: float = _NOISE.sigma_quadratic_per_m
    """Depth noise std per metre^2 of depth."""
    pixel_dropout_prob: float = _NOISE.pixel_dropout_prob
    """Random invalid pixels."""
    edge_threshold_m: float = _NOISE.edge_threshold_m
    """Depth jump that makes a pixel an edge pixel."""
    edge_dropout_prob: float = _NOISE.edge_dropout_prob
    """Probability an edge pixel is invalid."""
    aug_extrinsic_pos_std_m: float = _AUG.extrinsic_pos_std_m
    """Per-frame camera position calibration error used for the raw map."""
    aug_extrinsic_rot_std_rad: float = _AUG.extrinsic_rot_std_rad
    """Per-frame camera rotation calibration error."""
    aug_height_bias_std_m: float = _AUG.height_bias_std_m
    """Per-frame height offset of the raw map."""
    aug_cell_dropout_prob: float = _AUG.cell_dropout_prob
    """Random raw-map holes."""
    val_fraction: float = 0.1
    """Fraction of episodes in the validation split."""
    test_fraction: float = 0.1
    """Fraction of episodes in the test split."""
    compression: str = "zstd"
    """MCAP chunk compression: zstd, lz4 or none."""


def load_actor(args: Args):
    """(obs dict (N, D) -> action (N, 32), the policy's policy.json or {}); fails clearly without a policy."""
    if args.zero_actions:
        return lambda obs: jnp.zeros((obs["o_pro"].shape[0], 32)), {}
    if args.policies_dir is None:
        raise SystemExit("stage 02 needs a trained policy: pass --policies-dir <stage 01 policies/> "
                         "(the runner does), or --zero-actions for development runs")
    folder = args.policies_dir / args.policy_method
    if not folder.is_dir():
        have = sorted(p.name for p in args.policies_dir.iterdir()) if args.policies_dir.is_dir() else []
        raise SystemExit(f"{folder}: no policy folder (found {have}); re-run stage 01 or pick --policy-method")
    policy = checkpoint.load_policy(folder)
    if args.actor == "teacher":
        return policy.teacher, policy.config
    if args.actor == "student":
        return policy.student, policy.config
    raise SystemExit(f"--actor must be 'teacher' or 'student', got {args.actor!r}")


def main(args: Args) -> None:
    if args.num_envs < 1 or args.num_frames < 1 or args.record_every_steps < 1:
        raise SystemExit(f"num_envs, num_frames, record_every_steps must be >= 1: {args}")
    act, policy_config = load_actor(args)  # fail before any expensive setup
    out = args.out_dir / "dataset"
    out.mkdir(parents=True, exist_ok=True)
    (args.out_dir / "config.json").write_text(json.dumps(to_jsonable(dataclasses.asdict(args)), indent=2))

    # ---- env, camera rig, policy
    # the MDP the policy was trained in (gains, action scale: policy.json), on every terrain type and level
    env_cfg = recipes.eval_env_config(recipes.policy_env_config(policy_config))
    env = GaphlEnv(dataclasses.replace(env_cfg, curriculum_enabled=False, initial_level_max=terrain.NUM_LEVELS - 1,
                                       spawn_xy_noise_m=args.spawn_xy_range_m))
    cam_cfg = camera.CameraConfig(width_px=args.camera_width_px, height_px=args.camera_height_px,
                                  min_depth_m=args.min_depth_m, max_depth_m=args.max_depth_m)
    noise = camera.DepthNoiseConfig(args.noise_sigma_base_m, args.noise_sigma_linear, args.noise_sigma_quadratic_per_m,
                                    args.pixel_dropout_prob, args.edge_threshold_m, args.edge_dropout_prob)
    aug = camera.HeightmapAugmentConfig(args.aug_extrinsic_pos_std_m, args.aug_extrinsic_rot_std_rad,
                                        args.aug_height_bias_std_m, args.aug_cell_dropout_prob)
    rig = camera.make_rig(env.mj_model, cam_cfg, noise)
    n = args.num_envs

    # ---- one jitted block: record_every_steps control steps, then a frame of every env
    def take_frames(state, key):
        ps, info = state.pipeline_state, state.info
        tiles = terrain.Terrain(info["box_pos"], info["box_half_size"])
        shots = jax.vmap(lambda d, t, k: camera.capture(rig, env.mjx_model, d, t, k, aug))(
            ps, tiles, jax.random.split(key, n))
        yaw = jax.vmap(lambda q: camera.yaw_of_mat(camera.quat_to_mat(q)))(shots["base_quat_wxyz"])
        gt = grid.clip_heights(jax.vmap(terrain.heightmap)(tiles, shots["base_pos_m"], yaw))  # the policy's range
        return {**shots, "height_gt": gt, "command": info["command"], "terrain_type": info["terrain_type"],
                "terrain_level": info["terrain_level"]}

    @jax.jit
    def block(state, key):
        def one(carry, _):
            st, done = carry
            st = env.step(st, act(st.obs))
            return (st, done | (st.done > 0)), None

        (state, done), _ = jax.lax.scan(one, (state, jnp.zeros(n, bool)), None, length=args.record_every_steps)
        return state, done, take_frames(state, key)

    reset = jax.jit(env.reset)
    key = jax.random.PRNGKey(args.seed)

    # ---- rollout
    num_blocks = math.ceil(args.num_frames / n)
    writer = dataset.DepthDatasetWriter(str(out / dataset.DATASET_FILE), (cam_cfg.height_px, cam_cfg.width_px),
                                        # no run-specific paths inside the hashed dataset (reproducible bytes)
                                        config={"args": to_jsonable({k: v for k, v in dataclasses.asdict(args).items()
                                                                     if k not in ("out_dir", "policies_dir")}),
                                                "rig": to_jsonable(dataclasses.asdict(rig))},
                                        terrain_type_names=terrain.TERRAIN_TYPES, compression=args.compression)
    episode_id = np.arange(n, dtype=np.int64)
    next_episode = n
    written = 0
    stats = {"valid_cells": 0.0, "abs_err_sum": 0.0, "abs_err_count": 0.0, "depth_valid": 0.0}
    examples: dict[int, dict] = {}
    steps_per_block = args.record_every_steps
    t_compile = time.perf_counter()
    key, k0 = jax.random.split(key)
    state = reset(jax.random.split(k0, n))
    t_collect = None
    try:
        for b in range(num_blocks):
            if args.reset_every_steps and b > 0 and (b * steps_per_block) % args.reset_every_steps == 0:
                key, kr = jax.random.split(key)
                state = reset(jax.random.split(kr, n))
                episode_id = np.arange(next_episode, next_episode + n, dtype=np.int64)
                next_episode += n
            key, kb = jax.random.split(key)
            state, done, frames = block(state, kb)
            frames = jax.device_get(frames)
            done = np.asarray(done)
            if b == 0:
                t_collect = time.perf_counter()
                compile_s = t_collect - t_compile
            if done.any():
                episode_id[done] = np.arange(next_episode, next_episode + done.sum())
                next_episode += int(done.sum())
            take = min(n, args.num_frames - written)
            step_index = (b + 1) * steps_per_block
            batch = {
                "depth_m": frames["depth_m"], "height_raw": frames["height_raw"],
                "height_mask": frames["height_mask"], "height_gt": frames["height_gt"],
                "base_pos_m": frames["base_pos_m"], "base_quat_wxyz": frames["base_quat_wxyz"],
                "command": frames["command"], "episode_id": episode_id.copy(), "env_id": np.arange(n),
                "terrain_type": frames["terrain_type"].astype(np.int64),
                "terrain_level": frames["terrain_level"].astype(np.int64),
                "sim_time_ns": np.full(n, int(round(step_index * env.cfg.ctrl_dt_s * 1e9)), np.int64),
            }
            batch = {k: np.asarray(v)[:take] for k, v in batch.items()}
            bad = [k for k, v in batch.items() if v.dtype.kind == "f" and not np.all(np.isfinite(v))]
            if bad:
                raise SystemExit(f"block {b}: non-finite values in {bad} (simulation diverged); check the policy")
            writer.write_batch(batch)
            written += take
            m = batch["height_mask"]
            stats["valid_cells"] += float(m.mean()) * take
            stats["abs_err_sum"] += float(np.abs(batch["height_raw"] - batch["height_gt"])[m].sum())
            stats["abs_err_count"] += float(m.sum())
            stats["depth_valid"] += float((batch["depth_m"] > 0).mean()) * take
            for i in range(take):
                examples.setdefault(int(batch["terrain_type"][i]), {k: v[i] for k, v in batch.items()})
        writer.close()
    except BaseException:
        writer.abort()
        raise
    jax.block_until_ready(state.obs["o_pro"])
    collect_s = time.perf_counter() - t_collect
    frames_after_first = written - min(n, args.num_frames)

    # ---- splits and checksums
    back, _ = dataset.read_dataset(str(out / dataset.DATASET_FILE))  # validates the file we just wrote
    test_f, val_f = args.test_fraction, args.val_fraction
    splits = dataset.split_episodes(back["episode_id"], (1.0 - val_f - test_f, val_f, test_f), seed=args.seed)
    dataset.write_json_atomic(str(out / dataset.SPLITS_FILE), {
        "episodes": splits,
        "num_frames": {k: int(len(dataset.split_frame_indices(back["episode_id"], splits, k))) for k in splits},
        "fractions": {"train": 1.0 - val_f - test_f, "val": val_f, "test": test_f}, "seed": args.seed,
    })
    sums = dataset.write_checksums(str(out))

    # ---- figure
    write_figure(out / "depth_frames.png", env, rig, examples)

    metrics = {
        "num_frames": written, "num_episodes": int(len(np.unique(back["episode_id"]))),
        "compile_s": compile_s, "collect_s": collect_s,
        "frames_per_s": frames_after_first / collect_s if collect_s > 0 and frames_after_first > 0 else None,
        "device": str(jax.devices()[0]), "num_envs": n,
        "raw_valid_cell_fraction": stats["valid_cells"] / written,
        "raw_abs_err_m_valid_cells": stats["abs_err_sum"] / max(stats["abs_err_count"], 1.0),
        "depth_valid_pixel_fraction": stats["depth_valid"] / written,
        "frames_per_terrain_type": {terrain.TERRAIN_TYPES[t]: int((back["terrain_type"] == t).sum())
                                    for t in range(terrain.NUM_TERRAIN_TYPES)},
        "mcap_bytes": os.path.getsize(out / dataset.DATASET_FILE), "mcap_sha256": sums[dataset.DATASET_FILE],
    }
    (args.out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    print(json.dumps(metrics, indent=2))


def write_figure(path: Path, env: GaphlEnv, rig: camera.DepthRig, examples: dict[int, dict]) -> None:
    """Depth / raw map / ground truth for stairs, a gap, side-on stairs (robot at its default pose at the
    course's first edge), then one recorded frame per terrain type. Written to a temp file, then renamed."""
    # (title, course, base xy): the course's first edge 0.3 m ahead of (or beside) the base
    near = terrain.EVAL_RUNUP_M - 0.3
    scenes = [("stairs 15 cm (forward)", terrain.eval_stairs(0.15, 6), (near, 0.0)),
              ("gap 40 cm", terrain.eval_gap(0.40), (near, 0.0)),
              ("stairs 15 cm (side-on)", terrain.eval_stairs_sideways(0.15, 6), (0.0, near))]
    rows = []
    capture = jax.jit(lambda d, t, k: camera.capture(rig, env.mjx_model, d, t, k, None))
    for title, tile, xy in scenes:
        st = env.reset_with_terrain(jax.random.PRNGKey(0), tile.box_pos, tile.box_half_size, jnp.zeros(3), 0.0)
        ps = st.pipeline_state
        ps = mjx.kinematics(env.mjx_model, ps.replace(qpos=ps.qpos.at[0:2].set(jnp.asarray(xy, jnp.float32))))
        shot = jax.device_get(capture(ps, tile, jax.random.PRNGKey(1)))
        q = shot["base_quat_wxyz"]
        gt = np.asarray(grid.clip_heights(terrain.heightmap(tile, jnp.asarray(shot["base_pos_m"]),
                                                            camera.yaw_of_mat(camera.quat_to_mat(q)))))
        rows.append((title, shot["depth_m"], shot["height_raw"], shot["height_mask"], gt))
    for t, ex in sorted(examples.items()):
        rows.append((f"recorded: {terrain.TERRAIN_TYPES[t]} L{ex['terrain_level']}", ex["depth_m"], ex["height_raw"],
                     ex["height_mask"], ex["height_gt"]))
    fig, axes = plt.subplots(len(rows), 3, figsize=(11, 2.3 * len(rows)), squeeze=False)
    for r, (title, depth, raw, mask, gt) in enumerate(rows):
        vmin, vmax = float(np.min(gt)), float(np.max(gt))
        a = axes[r]
        im = a[0].imshow(np.where(depth > 0, depth, np.nan), cmap="viridis")
        a[0].set_title(f"{title}: depth (m)", fontsize=8)
        fig.colorbar(im, ax=a[0], fraction=0.03)
        ext = (-grid.LENGTH_X_M / 2, grid.LENGTH_X_M / 2, -grid.LENGTH_Y_M / 2, grid.LENGTH_Y_M / 2)
        a[1].imshow(np.where(mask, raw, np.nan).T, origin="lower", extent=ext, vmin=vmin - 0.05, vmax=vmax + 0.05,
                    cmap="terrain")
        a[1].set_title(f"raw height map ({100 * np.mean(mask):.0f}% valid)", fontsize=8)
        im = a[2].imshow(np.asarray(gt).T, origin="lower", extent=ext, vmin=vmin - 0.05, vmax=vmax + 0.05,
                         cmap="terrain")
        a[2].set_title("ground truth (m, rel. base)", fontsize=8)
        fig.colorbar(im, ax=a[2], fraction=0.03)
        for ax in a:
            ax.tick_params(labelsize=6)
    fig.suptitle("Under-base depth camera: image columns = base x (forward right), rows = base y (left up); "
                 "maps: x forward right, y left up", fontsize=8)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, path)


if __name__ == "__main__":
    main(tyro.cli(Args))
