"""The stages' figures whose data is not the library's own plot (stage 02's depth frames, stage 03's
reconstruction examples). Saved through ``gaphl.stage_io.save_figure`` (atomic, no run-specific metadata);
an empty or degenerate input says so on the figure instead of drawing empty axes.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib
import numpy as np
from mujoco import mjx

from gaphl import camera, grid, stage_io, terrain

matplotlib.use("Agg")


def depth_frames(path: Path, env, rig: camera.DepthRig, examples: dict[int, dict]) -> None:
    """Depth / raw map / ground truth for stairs, a gap, side-on stairs (robot at its default pose at the
    course's first edge), then one recorded frame per terrain type (stage 02)."""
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
    import matplotlib.pyplot as plt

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
    stage_io.save_figure(fig, path, dpi=90)


RELIEF_MIN_M = 0.04  # a frame "shows" stairs or a gap when its ground truth has a height jump at least this big
MIN_COLOUR_RANGE_M = 0.2  # the reconstruction figure's colour scale spans at least this much height


def pick_reconstruction_examples(d: dict, type_names: tuple[str, ...]) -> list[tuple[str, int]]:
    """Three distinct test frames for the reconstruction figure, with titles that say what they show.

    Wanted: frontal stairs (height changes along x, forward), a gap, side-facing stairs (changes along y). A
    wanted kind that the split does not hold (no frame of that terrain type with a jump >= ``RELIEF_MIN_M``) is
    replaced by the remaining frame with the most relief, titled by its terrain type and ``(flat)`` if it has
    none, so a title never promises terrain the frame does not show.
    """
    gt = np.asarray(d["gt_height"])
    jump_x = np.abs(np.diff(gt, axis=1)).max(axis=(1, 2), initial=0.0)  # along ix (forward)
    jump_y = np.abs(np.diff(gt, axis=2)).max(axis=(1, 2), initial=0.0)  # along iy (lateral)
    relief = np.maximum(jump_x, jump_y)
    names = np.array([type_names[t] for t in d["terrain_type"]]).astype(str)
    stairs, gaps = np.char.find(names, "stairs") >= 0, np.char.find(names, "gap") >= 0
    wanted = (("frontal stairs", stairs & (jump_x >= RELIEF_MIN_M) & (jump_x >= jump_y), jump_x),
              ("gap", gaps & (relief >= RELIEF_MIN_M), relief),
              ("side-facing stairs", stairs & (jump_y >= RELIEF_MIN_M) & (jump_y > jump_x), jump_y))
    picks: list[tuple[str, int]] = []
    used: set[int] = set()
    for label, ok, score in wanted:
        cand = [i for i in np.flatnonzero(ok) if i not in used]
        if cand:
            i = int(max(cand, key=lambda j: score[j]))
            picks.append((f"{label} ({names[i]})", i))
        else:
            rest = [i for i in range(len(gt)) if i not in used] or list(range(len(gt)))
            i = int(max(rest, key=lambda j: relief[j]))
            flat = relief[i] < RELIEF_MIN_M and "flat" not in names[i]
            shown = names[i] + (" (flat here)" if flat else "")
            picks.append((f"no {label} in the test split; {shown}", i))
        used.add(picks[-1][1])
    return picks


def reconstruction(path: Path, d: dict, type_names: tuple[str, ...], apply_fn, params, config) -> None:
    """Raw / reconstructed / ground truth for the frames of ``pick_reconstruction_examples`` (stage 03)."""
    import matplotlib.pyplot as plt

    picks = pick_reconstruction_examples(d, type_names)
    idx = np.array([i for _, i in picks])
    pred, _ = apply_fn(params, jnp.asarray(d["raw_height"][idx]), jnp.asarray(d["mask"][idx]))
    pred = np.asarray(pred)
    fig, axes = plt.subplots(len(picks), 3, figsize=(9, 3 * len(picks)), constrained_layout=True, squeeze=False)
    for r, (label, i) in enumerate(picks):
        gt = d["gt_height"][i]
        raw = np.where(d["mask"][i] > 0, d["raw_height"][i], np.nan)
        vmin, vmax = float(gt.min()), float(gt.max())
        if vmax - vmin < MIN_COLOUR_RANGE_M:  # a flat frame: a centimetre-wide colour scale would show noise only
            mid = 0.5 * (vmin + vmax)
            vmin, vmax = mid - MIN_COLOUR_RANGE_M / 2, mid + MIN_COLOUR_RANGE_M / 2
        for c, (title, img) in enumerate((("raw", raw), ("reconstructed", pred[r]), ("ground truth", gt))):
            ax = axes[r, c]
            # rows = ix (back -> front) shown bottom -> top; columns = iy shown left side on the left
            im = ax.imshow(img[:, ::-1], origin="lower", vmin=vmin, vmax=vmax, cmap="viridis")
            mae = f" (MAE {100 * np.abs(pred[r] - gt).mean():.1f} cm)" if c == 1 else ""
            ax.set_title(f"{title}{mae}", fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
        axes[r, 0].set_ylabel(label.replace("; ", ";\n"), fontsize=8)
        fig.colorbar(im, ax=axes[r, :], shrink=0.8, label="terrain_z - base_z (m)")
    fig.suptitle(f"U-Net reconstruction ({config.variant}); up = forward, left = robot's left")
    stage_io.save_figure(fig, path, dpi=110)
