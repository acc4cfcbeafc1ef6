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
10k frames. A new episode id starts at every respawn and at every fall (the env's auto-reset). The jitted
collection block and the loop around it: ``gaphl.perception.collection``.
"""

from __future__ import annotations

# isort: off
import gaphl.core.quiet_mjx  # noqa: F401  (first: drops mujoco.mjx's "Failed to import warp" lines)
# isort: on

import dataclasses
import os
from pathlib import Path
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from gaphl.core import stage_io as sio
from gaphl.core.cli import to_jsonable
from gaphl.evaluation import figures
from gaphl.perception import camera, collection, dataset
from gaphl.perception.camera import CameraConfig, DepthNoiseConfig, HeightmapAugmentConfig
from gaphl.rl import checkpoint, recipes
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
    backend: Literal["mjx", "native"] = "mjx"
    """The env's physics (gaphl.sim.physics): mjx or native (mujoco.batch on the host CPU; same MDP, same
    outputs within float32 rounding)."""
    num_envs: int = 100
    """Parallel environments (paper: 100)."""
    num_frames: int = 10_000
    """Frames to record (paper: 10,000)."""
    record_every_steps: int = 5
    """Control steps between frames: 5 x 20 ms = 10 Hz (paper)."""
    reset_every_steps: int = 250
    """Control steps after which all envs respawn on new random tiles (0: never)."""
    terrain_types: tuple[str, ...] = T.TERRAIN_TYPES
    """Tile types the envs respawn on, each drawn equally often (the paper: all; a type named twice is drawn
    twice as often): e.g. ``--terrain-types stepping_stones`` for a training collection of one type."""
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
    bad = sorted(set(args.terrain_types) - set(T.TERRAIN_TYPES)) or ([] if args.terrain_types else ["(none)"])
    sio.require(not bad, f"unknown --terrain-types {bad} (choose from {list(T.TERRAIN_TYPES)})",
                fix=f"pass --terrain-types {' '.join(T.TERRAIN_TYPES)}")
    act, policy_config = load_actor(args)  # fail before any expensive setup
    out = sio.fresh_output_dir(args.out_dir / "dataset")
    sio.write_config(args.out_dir, args)

    # ---- env, camera rig, policy
    # the MDP the policy was trained in (gains, action scale: policy.json), on every terrain type and level
    env_cfg = recipes.eval_env_config(recipes.policy_env_config(policy_config))
    env_cfg = dataclasses.replace(env_cfg, curriculum_enabled=False, initial_level_max=T.NUM_LEVELS - 1,
                                  spawn_xy_noise_m=args.spawn_xy_range_m, terrain_types=args.terrain_types)
    env = GaphlEnv(env_cfg, backend=args.backend)
    cam_cfg, aug = args.camera, args.augment
    rig = camera.make_rig(env.mj_model, cam_cfg, args.noise)
    n = args.num_envs
    block = collection.make_block(env, rig, act, n, args.record_every_steps, aug)  # steps, then frames

    # ---- rollout
    writer = dataset.DepthDatasetWriter(str(out / dataset.DATASET_FILE),
                                        (cam_cfg.height_px, cam_cfg.width_px),
                                        # no run-specific paths inside the hashed dataset (reproducible bytes)
                                        config={"args": to_jsonable({
                                                    k: v for k, v in dataclasses.asdict(args).items()
                                                    if k not in ("out_dir", "policies_dir")}),
                                                "camera": to_jsonable(cam_cfg),  # what stages 03-05 read
                                                "rig": to_jsonable(dataclasses.asdict(rig))},
                                        terrain_type_names=T.TERRAIN_TYPES, compression=args.compression)
    sio.compiling(f"the collection step ({n} envs x {args.record_every_steps} control steps + camera)",
                  "1.5-2 min")
    got = collection.collect(writer, env, block, jax.random.PRNGKey(args.seed), n, args.num_frames,
                             args.record_every_steps, args.reset_every_steps)
    written, compile_s, collect_s = got.num_frames, got.compile_s, got.collect_s

    # ---- splits and checksums
    back, _ = dataset.read_dataset(str(out / dataset.DATASET_FILE))  # validates the file we just wrote
    dataset.write_splits(str(out), back["episode_id"], args.val_fraction, args.test_fraction, args.seed)
    sums = dataset.write_checksums(str(out))

    # ---- figure
    sio.compiling("the scripted camera shots of depth_frames.png (reset on 3 courses + capture)", "10 s")
    figures.depth_frames(out / "depth_frames.png", env, rig, got.examples)

    timing = {"compile_s": compile_s, "collect_s": collect_s, "device": str(jax.devices()[0]),
              "frames_per_s": got.frames_after_first / collect_s
              if collect_s > 0 and got.frames_after_first > 0 else None}
    sio.write_run_info(args.out_dir, "timing", timing)
    metrics = {
        "num_frames": written, "num_episodes": int(len(np.unique(back["episode_id"]))), "num_envs": n,
        **got.quality_metrics(),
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
