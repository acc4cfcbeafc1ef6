"""Stage 02's depth collection: the jitted block (a few control steps of the policy, then one camera frame of
every env) and the loop that respawns the envs, numbers the episodes and streams the frames into the MCAP
writer (``gaphl.perception.dataset.DepthDatasetWriter``).

Episodes: env ``k`` starts as episode ``k``; a new episode id starts at every respawn of all envs (every
``reset_every_steps`` control steps) and at every fall (the env's auto-reset within a block).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from gaphl.perception import camera
from gaphl.perception.camera import HeightmapAugmentConfig
from gaphl.perception.dataset import DepthDatasetWriter
from gaphl.sim import acting, grid
from gaphl.sim import terrain as T


def make_block(env, rig: camera.DepthRig, act: Callable, num_envs: int, record_every_steps: int,
               augment: HeightmapAugmentConfig) -> Callable:
    """jit(block)(state, key) -> (state, done (N,) bool, frames): ``record_every_steps`` control steps of
    ``act`` (obs dict -> action), then a frame of every env: the camera's shots (depth, raw height map and
    mask, base pose), the ground-truth height map in the policy's range, command, terrain type and level.
    ``done``: an episode of that env ended in the block."""

    def take_frames(state, key):
        ps, info = state.pipeline_state, state.info
        tiles = T.Terrain(info["box_pos"], info["box_half_size"])
        shots = camera.capture(rig, env.physics, ps, tiles, jax.random.split(key, num_envs), augment)
        yaw = jax.vmap(lambda q: camera.yaw_of_mat(camera.quat_to_mat(q)))(shots["base_quat_wxyz"])
        gt = grid.clip_heights(jax.vmap(T.heightmap)(tiles, shots["base_pos_m"], yaw))  # the policy's range
        return {**shots, "height_gt": gt, "command": info["command"], "terrain_type": info["terrain_type"],
                "terrain_level": info["terrain_level"]}

    @jax.jit
    def block(state, key):
        state, dones = acting.generate_unroll(env, state, lambda st, _: act(st.obs),
                                              length=record_every_steps, record=lambda st, _: st.done > 0)
        return state, jnp.any(dones, axis=0), take_frames(state, key)  # done: an episode ended in the block

    return block


def frame_batch(frames: dict, episode_id: np.ndarray, take: int, sim_time_ns: int) -> dict[str, np.ndarray]:
    """The first ``take`` envs' frames of one block as a writer batch (keys = ``dataset.FRAME_FIELDS``)."""
    n = len(episode_id)
    batch = {
        "depth_m": frames["depth_m"], "height_raw": frames["height_raw"],
        "height_mask": frames["height_mask"], "height_gt": frames["height_gt"],
        "base_pos_m": frames["base_pos_m"], "base_quat_wxyz": frames["base_quat_wxyz"],
        "command": frames["command"], "episode_id": episode_id.copy(), "env_id": np.arange(n),
        "terrain_type": frames["terrain_type"].astype(np.int64),
        "terrain_level": frames["terrain_level"].astype(np.int64),
        "sim_time_ns": np.full(n, sim_time_ns, np.int64),
    }
    return {k: np.asarray(v)[:take] for k, v in batch.items()}


@dataclasses.dataclass
class Collected:
    """What ``collect`` wrote: frame count, running sums of the raw map's quality over the frames, the first
    frame of every terrain type (the figure's examples) and the wall times."""

    num_frames: int
    stats: dict[str, float]  # valid_cells, depth_valid: fraction x frames; abs_err_sum (m), abs_err_count
    examples: dict[int, dict]
    compile_s: float  # reset + the first block (compiling both)
    collect_s: float  # the blocks after the first
    frames_after_first: int  # frames written after the first block (the frames/s numerator)

    def quality_metrics(self) -> dict[str, float]:
        """The raw map's valid-cell fraction and mean error (m) on valid cells, the depth's valid pixels."""
        s, n = self.stats, self.num_frames
        return {"raw_valid_cell_fraction": s["valid_cells"] / n,
                "raw_abs_err_m_valid_cells": s["abs_err_sum"] / max(s["abs_err_count"], 1.0),
                "depth_valid_pixel_fraction": s["depth_valid"] / n}


def collect(writer: DepthDatasetWriter, env, block: Callable, key: jax.Array, num_envs: int, num_frames: int,
            record_every_steps: int, reset_every_steps: int) -> Collected:
    """Run ``block`` (``make_block``) until ``num_frames`` frames are written; all envs respawn on new random
    tiles every ``reset_every_steps`` control steps (0: never). Raises SystemExit on non-finite frames.
    Closes ``writer`` on success, aborts it on any error."""
    n = num_envs
    reset = jax.jit(env.reset)
    num_blocks = math.ceil(num_frames / n)
    episode_id = np.arange(n, dtype=np.int64)
    next_episode = n
    written = 0
    stats = {"valid_cells": 0.0, "abs_err_sum": 0.0, "abs_err_count": 0.0, "depth_valid": 0.0}
    examples: dict[int, dict] = {}
    t_compile = time.perf_counter()
    key, k0 = jax.random.split(key)
    state = reset(jax.random.split(k0, n))
    t_collect = None
    with writer:
        for b in range(num_blocks):
            if reset_every_steps and b > 0 and (b * record_every_steps) % reset_every_steps == 0:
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
            take = min(n, num_frames - written)
            step_index = (b + 1) * record_every_steps
            batch = frame_batch(frames, episode_id, take, int(round(step_index * env.cfg.ctrl_dt_s * 1e9)))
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
    jax.block_until_ready(state.obs["o_pro"])
    return Collected(num_frames=written, stats=stats, examples=examples, compile_s=compile_s,
                     collect_s=time.perf_counter() - t_collect,
                     frames_after_first=written - min(n, num_frames))
