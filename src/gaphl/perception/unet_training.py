"""Stage 03's data and training loop of the U-Net (``gaphl.perception.unet``).

Data: stage 02's frames (``gaphl.perception.dataset.load_dataset_dir``) or synthetic frames ->
``{split: columns}``, the columns the U-Net trains and is judged on (``raw_height``, ``mask``, ``gt_height``
(N, 25, 17), ``terrain_type``, ``terrain_level`` (N,) int, ``yaw_rad`` (N,); the test split also
``depth_m`` (N, H, W) for the figure). Training: one (variant, seed) run on a device-resident training
split, AdamW with warm-up and cosine decay, the best-validation-MAE weights kept, one JSONL row of loss and
validation metrics per evaluation, stopped at the step cap or when the validation MAE plateaus
(``plateaued``). With a ``progress_path`` the whole training state (weights, optimizer, best weights, key,
curve so far) is saved there at every evaluation (atomically), a later call continues from it exactly, and
``over_budget()`` true at an evaluation raises ``Stopped`` (the stage's ``--max-minutes``). The run-by-run
checkpoint folder: ``gaphl.perception.unet_runs``; the test metrics, tables and figures:
``gaphl.perception.unet_report``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tensorboardX import SummaryWriter

from gaphl.core import fileio, rotations
from gaphl.core import stage_io as sio
from gaphl.perception import dataset, unet
from gaphl.perception.unet_report import FIELDS, evaluate
from gaphl.sim import grid
from gaphl.sim.grid import HEIGHTMAP_SHAPE

Splits = dict[str, dict[str, np.ndarray]]


# ----------------------------------------------------------------------------------------------------------
# Data
# ----------------------------------------------------------------------------------------------------------


def synthetic_splits(num_frames: int) -> tuple[Splits, tuple[str, ...]]:
    """``unet.synthetic_frames`` (seed 12345, level 0) split 80/10/10 in order -> (splits, type names)."""
    d = unet.synthetic_frames(np.random.default_rng(12345), num_frames)
    n = num_frames
    d["terrain_level"] = np.zeros(n, np.int32)
    cut = {"train": slice(0, int(0.8 * n)), "val": slice(int(0.8 * n), int(0.9 * n)),
           "test": slice(int(0.9 * n), n)}
    return {s: {k: v[c] for k, v in d.items()} for s, c in cut.items()}, unet.SYNTHETIC_TERRAIN_TYPES


def dataset_splits(frames: dict[str, np.ndarray], meta: dict, episodes: dict[str, list[int]]
                   ) -> tuple[Splits, tuple[str, ...]]:
    """Stage 02's frames, metadata and episode splits (``dataset.load_dataset_dir``) -> (splits, terrain type
    names; a type beyond the metadata's names is named by its index)."""
    yaw = rotations.quat_yaw(frames["base_quat_wxyz"].T)
    columns = {"raw_height": frames["height_raw"], "mask": frames["height_mask"].astype(np.float32),
               "gt_height": frames["height_gt"], "terrain_type": frames["terrain_type"].astype(np.int32),
               "terrain_level": frames["terrain_level"].astype(np.int32), "yaw_rad": yaw.astype(np.float32)}
    splits = {}
    for name in ("train", "val", "test"):
        idx = dataset.split_frame_indices(frames["episode_id"], episodes, name)
        splits[name] = {k: v[idx] for k, v in columns.items()}
    test_idx = dataset.split_frame_indices(frames["episode_id"], episodes, "test")
    splits["test"]["depth_m"] = frames["depth_m"][test_idx]
    names = tuple(meta["terrain_type_names"])
    max_type = int(frames["terrain_type"].max(initial=0))
    if len(names) <= max_type:  # unlabeled types: name them by their index
        names = names + tuple(str(i) for i in range(len(names), max_type + 1))
    return splits, names



def validate_split(name: str, d: dict[str, np.ndarray], source: str) -> dict[str, np.ndarray]:
    """Check shapes / finiteness, zero the holes; raise naming the split, the field and the fix."""
    for k in FIELDS:
        if k not in d or d[k].shape[1:] != HEIGHTMAP_SHAPE:
            raise sio.ExpectedError(f"{source} split {name!r}: field {k!r} missing or not (N, 25, 17); "
                                    f"re-run stage 02_collect_depth")
    if len(d["gt_height"]) == 0:
        raise sio.ExpectedError(f"{source} split {name!r} is empty; collect more episodes in stage 02")
    if not np.all(np.isfinite(d["gt_height"])):
        raise sio.ExpectedError(f"{source} split {name!r}: gt_height has NaN/inf; re-run stage 02")
    mask = (np.asarray(d["mask"]) > 0.5).astype(np.float32)
    raw = np.where(mask > 0, np.nan_to_num(np.asarray(d["raw_height"], np.float32), nan=0.0), 0.0)
    if not np.all(np.isfinite(raw)):
        raise sio.ExpectedError(f"{source} split {name!r}: raw_height has inf on valid cells; "
                                "re-run stage 02")
    # heights in the policy's clipped range (grid.HEIGHT_RANGE_M); datasets from before the clip are mapped
    # into it here (idempotent for newer ones). The raw map's calibration bias may push a valid cell just past
    # a bound.
    raw = np.where(mask > 0, grid.clip_heights(raw), 0.0)
    out = dict(d)
    out.update(raw_height=raw.astype(np.float32), mask=mask,
               gt_height=grid.clip_heights(np.asarray(d["gt_height"], np.float32)))
    return out


def _load_stage02(dataset_dir: Path) -> tuple[Splits, tuple[str, ...], str, dict | None]:
    """One stage-02 dataset folder -> (its train/val/test columns, terrain type names, its name ``stage 02
    dataset <mcap sha256 prefix>``, its camera or None)."""
    frames, meta, episodes = sio.load_input(dataset.load_dataset_dir, dataset_dir, "02_collect_depth")
    sums = json.loads((Path(dataset_dir) / dataset.CHECKSUMS_FILE).read_text())
    raw, names = dataset_splits(frames, meta, episodes)
    return raw, names, f"stage 02 dataset {sums[dataset.DATASET_FILE][:12]}", (meta.get("config") or {}).get(
        "camera")


def add_training_frames(raw: Splits, names: tuple[str, ...], camera_meta: dict | None, extra_dir: Path
                        ) -> tuple[str, tuple[str, ...]]:
    """Append every frame of the stage-02 dataset ``extra_dir`` (all its splits) to ``raw["train"]``; its
    camera must be ``camera_meta`` (frames of another camera would train another sensor). -> (its name, the
    longer of the two type-name lists)."""
    more, more_names, source, camera = _load_stage02(extra_dir)
    sio.require(camera == camera_meta, f"--extra-train-dataset-dirs {extra_dir}: its camera differs from "
                "--dataset-dir's, so its frames would train another sensor", extra_dir,
                fix="collect it with the same stage-02 camera flags")
    shared = min(len(names), len(more_names))
    sio.require(names[:shared] == more_names[:shared], f"--extra-train-dataset-dirs {extra_dir}: terrain "
                f"types {more_names} do not match {names}", extra_dir, fix="collect it with the same code")
    train = raw["train"]
    for k in train:
        train[k] = np.concatenate([train[k], *(more[part][k] for part in ("train", "val", "test"))])
    return source, max(names, more_names, key=len)


def load_splits(dataset_dir: Path | None, synthetic_frames: int, edge_jump_threshold_m: float,
                extra_train_dirs: tuple[Path, ...] = ()
                ) -> tuple[Splits, tuple[str, ...], str, dict | None]:
    """Stage 02's dataset folder (or ``synthetic_frames`` > 0 synthetic frames) -> (validated splits with
    ``edge_target``, terrain type names, the data's name (no path: ``stage 02 dataset <mcap sha256
    prefix>``, ``+ <prefix> (train)`` per extra folder), the dataset's camera or None). Every frame of the
    ``extra_train_dirs`` datasets joins the training split (validation and test stay ``dataset_dir``'s)."""
    if synthetic_frames > 0:
        sio.require(not extra_train_dirs, "--extra-train-dataset-dirs needs a --dataset-dir, not "
                    "--synthetic-frames", fix="drop one of them")
        raw, names = synthetic_splits(synthetic_frames)
        source, camera_meta = f"synthetic ({synthetic_frames} frames)", None
    else:
        sio.require(dataset_dir is not None,
                    "pass --dataset-dir (stage 02's dataset/) or --synthetic-frames N",
                    fix=sio.rerun_command("03_train_unet"))
        raw, names, source, camera_meta = _load_stage02(dataset_dir)
        for extra in extra_train_dirs:
            more_source, names = add_training_frames(raw, names, camera_meta, extra)
            source += " + " + more_source.removeprefix("stage 02 dataset ") + " (train)"
    splits = {s: validate_split(s, raw[s], source) for s in ("train", "val", "test")}
    for d in splits.values():
        d["edge_target"] = unet.edge_targets(d["gt_height"], edge_jump_threshold_m)
    return splits, names, source, camera_meta


# ----------------------------------------------------------------------------------------------------------
# The stopping rule and the saved training state
# ----------------------------------------------------------------------------------------------------------


class Stopped(Exception):
    """The time budget ran out at an evaluation; the run's state is saved in its progress file."""


def plateaued(steps: list[int], val_mae: list[float], window_steps: float, rel_improvement: float) -> bool:
    """The stopping rule, checked after each evaluation: stop at step ``s`` when the best validation MAE of
    the last ``window_steps`` steps is not ``rel_improvement`` (relative) below the best before them (once
    there are evaluations on both sides). ``rel_improvement`` <= 0: never (train to the step cap).

    A window of fixed length (a fraction of the step cap, ``train``), not of the steps so far: a window that
    grows with the run is a few hundred steps long early on, where one noisy evaluation stops it."""
    s = steps[-1]
    if rel_improvement <= 0:
        return False
    cut = s - window_steps
    old = [m for t, m in zip(steps, val_mae, strict=True) if t <= cut]
    new = [m for t, m in zip(steps, val_mae, strict=True) if t > cut]
    return bool(old and new) and min(new) > (1.0 - rel_improvement) * min(old)


def save_progress(path: Path, state, meta: dict) -> None:
    """Write a training state pytree (its leaves) and a JSON-able ``meta`` to ``path`` (.npz) atomically."""
    leaves = jax.tree_util.tree_leaves(jax.device_get(state))
    arrays = {f"leaf_{i:04d}": np.asarray(x) for i, x in enumerate(leaves)}
    arrays["meta_json"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)

    fileio.write_atomic(path, write)


def load_progress(path: Path, template):
    """``save_progress``'s file -> (state with ``template``'s structure, meta); ValueError if it does not
    fit the template (other network or optimizer settings)."""
    leaves, treedef = jax.tree_util.tree_flatten(template)
    with np.load(path) as z:
        meta = json.loads(bytes(z["meta_json"]).decode())
        loaded = [z[f"leaf_{i:04d}"] for i in range(len(leaves)) if f"leaf_{i:04d}" in z]
        extra = len(z.files) - 1 - len(leaves)
    if extra or len(loaded) != len(leaves) or any(
            a.shape != np.shape(b) or a.dtype != np.asarray(b).dtype for a, b in zip(loaded, leaves,
                                                                                     strict=True)):
        raise ValueError(f"{path}: the saved training state does not fit this run's network/optimizer; "
                         f"remove it to restart the run")
    return jax.tree_util.tree_unflatten(treedef, [jnp.asarray(x) for x in loaded]), meta


# ----------------------------------------------------------------------------------------------------------
# ALGO LOGIC: training (device-resident data, chunks of jitted steps)
# ----------------------------------------------------------------------------------------------------------


def _chunk_fn(step_fn, train_split: dict, batch_size: int, flip_augment: bool, chunk: int) -> Callable:
    """``train_chunk(params, opt_state, key, num_active)``: ``num_active`` steps of one jitted step (step i
    uses the i-th of ``chunk`` keys split from ``key``) -> (params, opt_state, mean loss, mean aux).

    A Python loop over one jitted step, not a ``lax.scan``: XLA:CPU runs the convolutions inside a while
    loop ~18x slower (measured on the 2-core CPU: 3.2 s vs 0.18 s per step); on a GPU the per-step dispatch
    costs well under a millisecond. ``train`` is an argument of the jitted step, not a closure, so the
    training split is not baked into the program as constants. Losses stay on the device until the chunk
    ends."""
    num_train = train_split["gt_height"].shape[0]

    @jax.jit
    def train_step(params, opt_state, key, train):
        """One step on a random batch (with a random left-right flip of every map)."""
        k_idx, k_flip = jax.random.split(key)
        idx = jax.random.randint(k_idx, (batch_size,), 0, num_train)
        flip = jax.random.bernoulli(k_flip, 0.5 if flip_augment else 0.0, (batch_size, 1, 1))
        batch = {n: jnp.where(flip, v[idx][:, :, ::-1], v[idx]) for n, v in train.items()}
        return step_fn(params, opt_state, batch)

    def train_chunk(params, opt_state, key, num_active):
        keys = jax.random.split(key, chunk)
        loss_sum, aux_sum = jnp.float32(0.0), None
        for i in range(num_active):
            params, opt_state, loss, aux = train_step(params, opt_state, keys[i], train_split)
            loss_sum = loss_sum + loss
            aux_sum = aux if aux_sum is None else jax.tree_util.tree_map(jnp.add, aux_sum, aux)
        aux_mean = jax.tree_util.tree_map(lambda x: x / num_active, aux_sum)
        return params, opt_state, loss_sum / num_active, aux_mean

    return train_chunk


def train(config: unet.UNetConfig, splits: Splits, seed: int, metrics_fn, *, num_steps: int, batch_size: int,
          learning_rate: float, weight_decay: float, flip_augment: bool, eval_every: int,
          eval_batch_size: int, run_info_dir: Path, progress_path: Path | None = None,
          over_budget: Callable[[], bool] | None = None, plateau_rel_improvement: float = 0.0,
          plateau_window_fraction: float = 0.25) -> tuple[dict, list[dict], dict]:
    """Train one (variant, seed) on ``splits["train"]`` (with ``edge_target``); evaluate on ``splits["val"]``
    every ``eval_every`` steps -> (the best-validation-MAE params, the curve rows (step, loss and its terms,
    val MAE / BCE / Dice), a summary: steps run, what stopped it, best step and its val MAE).

    Stops at ``num_steps`` or when ``plateaued`` over a window of ``plateau_window_fraction * num_steps``
    steps (the learning-rate schedule spans ``num_steps`` either way).
    With ``progress_path``: continues from the state saved there, saves it after every evaluation, and raises
    ``Stopped`` there once ``over_budget()`` is true. Under ``run_info_dir`` (unhashed): TensorBoard logs
    (``tb/<variant>_seed<s>``) and ``steps_per_s_<variant>_seed<s>.jsonl``. Raises SystemExit when the loss
    is not finite."""
    key = jax.random.PRNGKey(seed)
    key, init_key = jax.random.split(key)
    params = unet.init_params(config, init_key)
    schedule = optax.warmup_cosine_decay_schedule(0.0, learning_rate, max(1, num_steps // 20),
                                                  max(2, num_steps), learning_rate * 0.05)
    optimizer = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(schedule, weight_decay=weight_decay))
    state = {"params": params, "opt_state": optimizer.init(params), "best_params": params, "key": key}
    meta = {"done": 0, "best_val_mae_cm": None, "best_step": 0, "rows": []}
    name = f"{config.variant} seed {seed}"
    if progress_path is not None and progress_path.is_file():
        state, meta = load_progress(progress_path, state)
        print(f"[{name}] continuing from step {meta['done']} ({progress_path})", flush=True)
    chunk = max(1, min(eval_every, num_steps))
    train_split = {k: jnp.asarray(splits["train"][k]) for k in (*FIELDS, "edge_target")}
    train_chunk = _chunk_fn(unet.make_train_step(config, optimizer), train_split, batch_size, flip_augment,
                            chunk)
    # TensorBoard event files carry the time and host in their names: run-specific, so in run_info/ (unhashed)
    writer = SummaryWriter(str(run_info_dir / "tb" / f"{config.variant}_seed{seed}"))
    speed_log = (run_info_dir / f"steps_per_s_{config.variant}_seed{seed}.jsonl").open("a")
    t0, done0, rows = time.time(), meta["done"], meta["rows"]
    stopped_by = "step cap"
    sio.compiling(f"the U-Net training step ({config.variant}, batch {batch_size}, features "
                  f"{list(config.features)})", "10 s")
    with speed_log:
        while meta["done"] < num_steps:
            n = min(chunk, num_steps - meta["done"])
            key, sub = jax.random.split(state["key"])
            params, opt_state, loss, aux = train_chunk(state["params"], state["opt_state"], sub, n)
            state.update(params=params, opt_state=opt_state, key=key)
            meta["done"] += n
            done, loss = meta["done"], float(loss)
            if not np.isfinite(loss):
                raise SystemExit(f"03_train_unet: loss became {loss} at step {done} ({name}); lower "
                                 "--learning-rate")
            val = evaluate(metrics_fn, params, splits["val"], eval_batch_size)
            val_dice = unet.dice_from_sums(val["dice_intersection"].sum(), val["dice_sum_probs"].sum(),
                                           val["dice_sum_targets"].sum())
            row = {"step": done, "loss": loss, **{k: float(v) for k, v in aux.items()},
                   "val_mae_cm": float(val["mae_cm"].mean()), "val_bce": float(val["bce"].mean()),
                   "val_dice": float(val_dice)}
            rows.append(row)
            steps_per_s = (done - done0) / max(time.time() - t0, 1e-9)
            speed_log.write(json.dumps({"step": done, "steps_per_s": steps_per_s}) + "\n")
            for k, v in {**row, "steps_per_s": steps_per_s}.items():
                if k != "step":
                    writer.add_scalar(k, v, done)
            if meta["best_val_mae_cm"] is None or row["val_mae_cm"] < meta["best_val_mae_cm"]:
                meta.update(best_val_mae_cm=row["val_mae_cm"], best_step=done)
                state["best_params"] = params
            print(f"[{name}] step {done}/{num_steps} loss {loss:.4f} val MAE {row['val_mae_cm']:.2f} cm  "
                  f"{steps_per_s:.1f} steps/s", flush=True)
            if plateaued([r["step"] for r in rows], [r["val_mae_cm"] for r in rows],
                         plateau_window_fraction * num_steps, plateau_rel_improvement):
                stopped_by = "plateau"
                break
            if progress_path is not None and done < num_steps:
                save_progress(progress_path, state, meta)
                if over_budget is not None and over_budget():
                    writer.close()
                    raise Stopped(f"{name}: stopped at step {done}, state saved in {progress_path}")
    writer.close()
    summary = {"steps": meta["done"], "stopped_by": stopped_by, "best_step": meta["best_step"],
               "best_val_mae_cm": meta["best_val_mae_cm"], "num_steps_cap": num_steps}
    return state["best_params"], rows, summary
