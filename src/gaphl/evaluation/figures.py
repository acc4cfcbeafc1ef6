"""Stage 02's figure: depth image, raw height map and ground truth on scripted courses and recorded frames.

Saved through ``gaphl.core.stage_io.save_figure`` (atomic, no run-specific metadata). Stage 03's
reconstruction figure is in ``gaphl.perception.unet_report`` (so stage 03 imports neither MJX nor the camera).
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib
import numpy as np

from gaphl.core import stage_io as sio
from gaphl.perception import camera
from gaphl.sim import grid
from gaphl.sim import terrain as T

matplotlib.use("Agg")


def depth_frames(path: Path, env, rig: camera.DepthRig, examples: dict[int, dict]) -> None:
    """Depth / raw map / ground truth for stairs, a gap, side-on stairs (robot at its default pose at the
    course's first edge), then one recorded frame per terrain type (stage 02)."""
    # (title, course, base xy): the course's first edge 0.3 m ahead of (or beside) the base
    near = T.EVAL_RUNUP_M - 0.3
    scenes = [("stairs 15 cm (forward)", T.eval_stairs(0.15, 6), (near, 0.0)),
              ("gap 40 cm", T.eval_gap(0.40), (near, 0.0)),
              ("stairs 15 cm (side-on)", T.eval_stairs_sideways(0.15, 6), (0.0, near))]
    rows = []

    @jax.jit  # one program for the three shots (op by op, they took about a minute on the CPU, every run)
    def shoot(tile: T.Terrain, xy: jax.Array) -> tuple[dict, jax.Array]:
        st = env.reset_with_terrain(jax.random.PRNGKey(0), tile.box_pos, tile.box_half_size, jnp.zeros(3),
                                    0.0)
        ps = st.pipeline_state
        one = jax.tree_util.tree_map(lambda x: x[None], (ps.replace(qpos=ps.qpos.at[0:2].set(xy)), tile))
        shot = camera.capture(rig, env.physics, *one, jax.random.PRNGKey(1)[None], None)
        shot = jax.tree_util.tree_map(lambda x: x[0], shot)
        yaw = camera.yaw_of_mat(camera.quat_to_mat(shot["base_quat_wxyz"]))
        return shot, grid.clip_heights(T.heightmap(tile, shot["base_pos_m"], yaw))

    for title, tile, xy in scenes:
        shot, gt = jax.device_get(shoot(tile, jnp.asarray(xy, jnp.float32)))
        rows.append((title, shot["depth_m"], shot["height_raw"], shot["height_mask"], np.asarray(gt)))
    for t, ex in sorted(examples.items()):
        rows.append((f"recorded: {T.TERRAIN_TYPES[t]} L{ex['terrain_level']}", ex["depth_m"],
                     ex["height_raw"],
                     ex["height_mask"], ex["height_gt"]))
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(rows), 3, figsize=(11, 2.3 * len(rows)), squeeze=False)
    for r, (title, depth, raw, mask, gt) in enumerate(rows):
        vmin, vmax = float(np.min(gt)), float(np.max(gt))
        a = axes[r]
        im = a[0].imshow(np.where(depth > 0, depth, np.nan), cmap="viridis")
        a[0].set_title(f"{title}: depth (m)", fontsize=8)
        fig.colorbar(im, ax=a[0], fraction=0.03)
        ext = (-grid.LENGTH_X_M / 2, grid.LENGTH_X_M / 2, -grid.LENGTH_Y_M / 2, grid.LENGTH_Y_M / 2)
        a[1].imshow(np.where(mask, raw, np.nan).T, origin="lower", extent=ext, vmin=vmin - 0.05, vmax=vmax
                    + 0.05,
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
    sio.save_figure(fig, path, dpi=90)
