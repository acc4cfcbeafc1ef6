"""Stage 03's data and training loop of the U-Net (``gaphl.perception.unet``).

Data: stage 02's frames (``gaphl.perception.dataset.load_dataset_dir``) or synthetic frames ->
``{split: columns}``, the columns the U-Net trains and is judged on (``raw_height``, ``mask``, ``gt_height``
(N, 25, 17), ``terrain_type``, ``terrain_level`` (N,) int, ``yaw_rad`` (N,); the test split also
``depth_m`` (N, H, W) for the figure). Training: one (variant, seed) run on a device-resident training
split, AdamW with warm-up and cosine decay, the best-validation-MAE weights kept, one JSONL row of loss and
validation metrics per evaluation. The test metrics, tables and figures: ``gaphl.perception.unet_report``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tensorboardX import SummaryWriter

from gaphl.core import rotations
from gaphl.core import stage_io as sio
from gaphl.perception import dataset, unet
from gaphl.perception.unet_report import FIELDS, evaluate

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


# ----------------------------------------------------------------------------------------------------------
# ALGO LOGIC: training (device-resident data, chunks of jitted steps)
# ----------------------------------------------------------------------------------------------------------


def train(config: unet.UNetConfig, splits: Splits, seed: int, metrics_fn, *, num_steps: int, batch_size: int,
          learning_rate: float, weight_decay: float, flip_augment: bool, eval_every: int,
          eval_batch_size: int, curve_path: Path, run_info_dir: Path) -> dict:
    """Train one (variant, seed) on ``splits["train"]`` (with ``edge_target``); evaluate on ``splits["val"]``
    every ``eval_every`` steps -> the best-validation-MAE params.

    Writes ``curve_path`` (JSONL: step, loss and its terms, val MAE / BCE / Dice per evaluation) and, under
    ``run_info_dir`` (unhashed), TensorBoard logs (``tb/<variant>_seed<s>``) and
    ``steps_per_s_<variant>_seed<s>.jsonl``. Raises SystemExit when the loss is not finite."""
    key = jax.random.PRNGKey(seed)
    key, init_key = jax.random.split(key)
    params = unet.init_params(config, init_key)
    schedule = optax.warmup_cosine_decay_schedule(0.0, learning_rate, max(1, num_steps // 20),
                                                  max(2, num_steps), learning_rate * 0.05)
    optimizer = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(schedule, weight_decay=weight_decay))
    opt_state = optimizer.init(params)
    step_fn = unet.make_train_step(config, optimizer)
    train_split = {k: jnp.asarray(splits["train"][k]) for k in (*FIELDS, "edge_target")}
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
        """``num_active`` steps of ``train_step`` (step i uses the i-th of ``chunk`` keys split from ``key``).

        A Python loop over one jitted step, not a ``lax.scan``: XLA:CPU runs the convolutions inside a while
        loop ~18x slower (measured on the 2-core CPU: 3.2 s vs 0.18 s per step); on a GPU the per-step
        dispatch costs well under a millisecond. ``train`` is an argument of the jitted step, not a closure,
        so the training split is not baked into the program as constants. Losses stay on the device until the
        chunk ends."""
        keys = jax.random.split(key, chunk)
        loss_sum, aux_sum = jnp.float32(0.0), None
        for i in range(num_active):
            params, opt_state, loss, aux = train_step(params, opt_state, keys[i], train_split)
            loss_sum = loss_sum + loss
            aux_sum = aux if aux_sum is None else jax.tree_util.tree_map(jnp.add, aux_sum, aux)
        aux_mean = jax.tree_util.tree_map(lambda x: x / num_active, aux_sum)
        return params, opt_state, loss_sum / num_active, aux_mean

    curve_path.parent.mkdir(parents=True, exist_ok=True)
    # TensorBoard event files carry the time and host in their names: run-specific, so in run_info/ (unhashed)
    writer = SummaryWriter(str(run_info_dir / "tb" / f"{config.variant}_seed{seed}"))
    speed_log = (run_info_dir / f"steps_per_s_{config.variant}_seed{seed}.jsonl").open("w")
    best_mae, best_params = np.inf, params
    chunk = max(1, min(eval_every, num_steps))
    t0, done = time.time(), 0
    sio.compiling(f"the U-Net training step ({config.variant}, batch {batch_size}, features "
                  f"{list(config.features)})", "10 s")
    with curve_path.open("w") as log, speed_log:
        for _ in range(0, num_steps, chunk):
            n = min(chunk, num_steps - done)
            key, sub = jax.random.split(key)
            params, opt_state, loss, aux = train_chunk(params, opt_state, sub, n)
            done += n
            loss = float(loss)
            if not np.isfinite(loss):
                raise SystemExit(f"03_train_unet: loss became {loss} at step {done} ({config.variant}, "
                                 f"seed {seed}); lower --learning-rate")
            val = evaluate(metrics_fn, params, splits["val"], eval_batch_size)
            val_dice = unet.dice_from_sums(val["dice_intersection"].sum(), val["dice_sum_probs"].sum(),
                                           val["dice_sum_targets"].sum())
            row = {"step": done, "loss": loss, **{k: float(v) for k, v in aux.items()},
                   "val_mae_cm": float(val["mae_cm"].mean()), "val_bce": float(val["bce"].mean()),
                   "val_dice": float(val_dice)}
            steps_per_s = done / (time.time() - t0)
            log.write(json.dumps(row) + "\n")
            speed_log.write(json.dumps({"step": done, "steps_per_s": steps_per_s}) + "\n")
            for k, v in {**row, "steps_per_s": steps_per_s}.items():
                if k != "step":
                    writer.add_scalar(k, v, done)
            if row["val_mae_cm"] < best_mae:
                best_mae, best_params = row["val_mae_cm"], params
            print(f"[{config.variant} seed {seed}] step {done}/{num_steps} loss {loss:.4f} val MAE "
                  f"{row['val_mae_cm']:.2f} cm  {steps_per_s:.1f} steps/s", flush=True)
    writer.close()
    return best_params
