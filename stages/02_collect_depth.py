"""Stage 02: roll out the trained policy with the under-base depth camera -> the depth / height-map dataset.

Paper Sec. III-E and IV-B-2: 100 parallel envs over all terrain types and levels with random commands, a
virtual downward depth camera under the base, frames recorded at 10 Hz (every 5th 50 Hz control step):
base pose, depth image, raw height map (+ the paper's extra "sensor artifacts and calibration errors"
noise) and its mask, ground-truth height map, terrain type and level, command; 10,000 frames.

Inputs:  ``--policies-dir`` (stage 01's ``policies/``; ``--policy-method`` picks the folder). Without it the
         stage fails, unless ``--zero-actions`` (development only: the robot just holds its default pose).
Outputs (under ``--out-dir``):
  ``dataset/depth.mcap``        frames, one typed JSON-schema channel per stream
                                (``gaphl.perception.dataset``)
  ``dataset/splits.json``       train/val/test episode ids and frame counts (split by episode)
  ``dataset/checksums.json``    sha256 of depth.mcap (``gaphl.perception.dataset.load_dataset_dir`` verifies
                                it)
  ``dataset/depth_frames.png``  depth / raw map / ground truth on stairs, a gap, side-on stairs + random
                                frames
  ``config.json``, ``metrics.json`` (frames, raw-map coverage and error); ``run_info/timing.json`` (compile
  and collection wall times, frames/s, device: never hashed, so a rebuild on the same inputs gives the same
  dataset)

The camera (``--camera.*``, ``--noise.*``, ``--augment.*``: ``gaphl.perception.camera``'s config dataclasses,
nested one level) is written into the MCAP metadata (``config.rig``); stages 03-05 read it from there, never
from a flag.

Every env spawns on a random (type, level) tile (curriculum off, levels uniform over all 10) at a random point
within ``--spawn-xy-range-m`` of its centre; every
``--reset-every-steps`` control steps all envs respawn on new random tiles, so 100 envs see ~2 tiles each per
10k frames. A new episode id starts at every respawn and at every fall (the env's auto-reset).
"""

from __future__ import annotations

# isort: off
import gaphl.core.quiet_mjx  # noqa: F401  (first: drops mujoco.mjx's "Failed to import warp" lines)
# isort: on

import dataclasses
import math
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from gaphl.core import fileio
from gaphl.core import stage_io as sio
from gaphl.core.cli import to_jsonable
from gaphl.evaluation import figures
from gaphl.perception import camera, dataset
from gaphl.perception.camera import CameraConfig, DepthNoiseConfig, HeightmapAugmentConfig
from gaphl.rl import checkpoint, recipes
from gaphl.sim import acting, grid
from gaphl.sim import terrain as T
from gaphl.sim.env import GaphlEnv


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
    risers, gap edges and stones even for a policy that walks little; a spawn over a gap falls and
    respawns."""
    camera: CameraConfig = CameraConfig()
    """The depth camera (resolution, footprint, range): ``--camera.width-px`` etc."""
    noise: DepthNoiseConfig = DepthNoiseConfig()
    """Depth noise (D435i-like): ``--noise.sigma-base-m`` etc."""
    augment: HeightmapAugmentConfig = HeightmapAugmentConfig()
    """Calibration errors and holes of the raw height map: ``--augment.cell-dropout-prob`` etc."""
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
    sio.require(args.actor in ("teacher", "student"),
                f"--actor must be teacher or student, not {args.actor!r}",
                fix="pass --actor teacher")
    sio.require(args.policies_dir is not None, "stage 02 needs a trained policy (--policies-dir, stage 01's "
                "policies/; or --zero-actions for development runs)",
                fix=sio.rerun_command("02_collect_depth"))
    folder = args.policies_dir / args.policy_method
    if args.policies_dir.is_dir() and not folder.is_dir():
        have = sorted(p.name for p in args.policies_dir.iterdir())
        raise sio.ExpectedError(f"no policy folder {args.policy_method!r} (found {have})", folder,
                                f"pass --policy-method {have[0]}" if have else sio.rerun_command(
                                    "01_train_teacher_student", folder, force=True))
    policy = sio.load_input(checkpoint.load_policy, folder, "01_train_teacher_student")
    return (policy.teacher if args.actor == "teacher" else policy.student), policy.config


def main(args: Args) -> None:
    for name in ("num_envs", "num_frames", "record_every_steps"):
        sio.require(getattr(args, name) >= 1,
                    f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}",
                    fix=f"pass --{name.replace('_', '-')} 1")
    act, policy_config = load_actor(args)  # fail before any expensive setup
    out = sio.fresh_output_dir(args.out_dir / "dataset")
    sio.write_config(args.out_dir, args)

    # ---- env, camera rig, policy
    # the MDP the policy was trained in (gains, action scale: policy.json), on every terrain type and level
    env_cfg = recipes.eval_env_config(recipes.policy_env_config(policy_config))
    env = GaphlEnv(dataclasses.replace(env_cfg, curriculum_enabled=False, initial_level_max=T.NUM_LEVELS - 1,
                                       spawn_xy_noise_m=args.spawn_xy_range_m))
    cam_cfg, aug = args.camera, args.augment
    rig = camera.make_rig(env.mj_model, cam_cfg, args.noise)
    n = args.num_envs

    # ---- one jitted block: record_every_steps control steps, then a frame of every env
    def take_frames(state, key):
        ps, info = state.pipeline_state, state.info
        tiles = T.Terrain(info["box_pos"], info["box_half_size"])
        shots = jax.vmap(lambda d, t, k: camera.capture(rig, env.mjx_model, d, t, k, aug))(
            ps, tiles, jax.random.split(key, n))
        yaw = jax.vmap(lambda q: camera.yaw_of_mat(camera.quat_to_mat(q)))(shots["base_quat_wxyz"])
        gt = grid.clip_heights(jax.vmap(T.heightmap)(tiles, shots["base_pos_m"], yaw))  # the policy's range
        return {**shots, "height_gt": gt, "command": info["command"], "terrain_type": info["terrain_type"],
                "terrain_level": info["terrain_level"]}

    @jax.jit
    def block(state, key):
        state, dones = acting.generate_unroll(env, state, lambda st, _: act(st.obs),
                                              length=args.record_every_steps,
                                              record=lambda st, _: st.done > 0)
        return state, jnp.any(dones, axis=0), take_frames(state, key)  # done: an episode ended in the block

    reset = jax.jit(env.reset)
    key = jax.random.PRNGKey(args.seed)

    # ---- rollout
    num_blocks = math.ceil(args.num_frames / n)
    writer = dataset.DepthDatasetWriter(str(out / dataset.DATASET_FILE),
                                        (cam_cfg.height_px, cam_cfg.width_px),
                                        # no run-specific paths inside the hashed dataset (reproducible bytes)
                                        config={"args": to_jsonable({
                                                    k: v for k, v in dataclasses.asdict(args).items()
                                                    if k not in ("out_dir", "policies_dir")}),
                                                "camera": to_jsonable(cam_cfg),  # what stages 03-05 read
                                                "rig": to_jsonable(dataclasses.asdict(rig))},
                                        terrain_type_names=T.TERRAIN_TYPES, compression=args.compression)
    episode_id = np.arange(n, dtype=np.int64)
    next_episode = n
    written = 0
    stats = {"valid_cells": 0.0, "abs_err_sum": 0.0, "abs_err_count": 0.0, "depth_valid": 0.0}
    examples: dict[int, dict] = {}
    steps_per_block = args.record_every_steps
    sio.compiling(f"the collection step ({n} envs x {args.record_every_steps} control steps + camera)",
                  "3 min")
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
                raise SystemExit(f"block {b}: non-finite values in {bad} (simulation diverged); "
                                 "check the policy")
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
    fileio.write_json_atomic(out / dataset.SPLITS_FILE, {
        "episodes": splits,
        "num_frames": {k: int(len(dataset.split_frame_indices(back["episode_id"], splits, k)))
                       for k in splits},
        "fractions": {"train": 1.0 - val_f - test_f, "val": val_f, "test": test_f}, "seed": args.seed,
    }, sort_keys=True)
    sums = dataset.write_checksums(str(out))

    # ---- figure
    sio.compiling("the scripted camera shots of depth_frames.png (reset on 3 courses + capture)", "1 min")
    figures.depth_frames(out / "depth_frames.png", env, rig, examples)

    timing = {"compile_s": compile_s, "collect_s": collect_s, "device": str(jax.devices()[0]),
              "frames_per_s": frames_after_first / collect_s if collect_s > 0 and frames_after_first > 0
              else None}
    sio.write_run_info(args.out_dir, "timing", timing)
    metrics = {
        "num_frames": written, "num_episodes": int(len(np.unique(back["episode_id"]))), "num_envs": n,
        "raw_valid_cell_fraction": stats["valid_cells"] / written,
        "raw_abs_err_m_valid_cells": stats["abs_err_sum"] / max(stats["abs_err_count"], 1.0),
        "depth_valid_pixel_fraction": stats["depth_valid"] / written,
        "frames_per_terrain_type": {T.TERRAIN_TYPES[t]: int((back["terrain_type"] == t).sum())
                                    for t in range(T.NUM_TERRAIN_TYPES)},
        "mcap_bytes": os.path.getsize(out / dataset.DATASET_FILE), "mcap_sha256": sums[dataset.DATASET_FILE],
    }
    sio.write_metrics(args.out_dir, metrics)
    print(f"wrote {written} frames ({metrics['num_episodes']} episodes) to {out}; compile {compile_s:.0f} s, "
          f"collection {collect_s:.1f} s; raw map {100 * metrics['raw_valid_cell_fraction']:.0f} % "
          f"valid cells, {100 * metrics['raw_abs_err_m_valid_cells']:.1f} cm mean error", flush=True)


if __name__ == "__main__":
    sio.run(main, Args)
