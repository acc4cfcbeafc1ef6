"""The single-frame height-map reconstructor (paper Sec. III-E): a compact U-Net with a height and an edge
head.

Input: the raw under-base height map of the depth camera (``grid.HEIGHTMAP_SHAPE`` = (25, 17), values
``terrain_z - base_z`` in metres, holes anywhere, NaN allowed there) and its validity mask (1 = measured).
Output: the refined height map (metres, same convention) and edge logits (training-time auxiliary head).

Everything a consumer needs is in a self-describing folder (``save_unet`` / ``load_unet``): the network
config, the input normalization and the weights. ``apply_fn(params, raw_height_m, mask)`` does the
normalization itself, so callers pass the camera's map as is.

Normalization (inside the network, export-friendly): ``centre_m`` = mean of the valid cells of the frame
(``default_centre_m`` when none is valid); network input channel 0 = ``(raw - centre_m) / height_scale_m`` on
valid cells and 0 (the constant fill) on holes; channel 1 = the mask; with ``level_channel`` a channel 2,
constant over the grid, ``(centre_m - default_centre_m) / height_scale_m`` (the level that centring removes).
The height head predicts ``(height - centre_m) / height_scale_m``.

The 25 x 17 map is zero-padded (mask 0 = "not measured") to a multiple of ``2 ** (levels - 1)`` and the
outputs cropped back; down-sampling is a stride-2 convolution, up-sampling a nearest-neighbour repeat
followed by a 3 x 3 convolution (no ``jax.image.resize``), so the graph exports to ONNX with a dynamic batch.

Edge targets (``edge_targets``): a thresholded Sobel on the ground-truth height map (OpenCV, 3 x 3 kernel,
replicated border). ``|Sobel| / 4`` equals the height jump ``d`` for a straight step, and marks the cells on
both sides of it; a cell is an edge when that estimated jump is ``>= edge_jump_threshold_m`` (default 4 cm:
stair risers (>= 5 cm) and gap rims are edges, rough-ground bumps of 1-3 cm are not).

Losses: ``L1`` on heights in normalized units, ``bce_with_logits`` (mean over cells), ``dice_loss`` = soft
Dice pooled over the whole batch with smooth 1 (``1 - (2 sum p t + 1) / (sum p + sum t + 1)``: 0, not NaN, for
an empty target and prediction; pooling keeps edge-free flat frames from dominating the metric).

Loss variants (the paper's ablation): ``ours`` = L1 + lambda (BCE + Dice), ``only_dice`` = L1 + lambda Dice,
``only_bce`` = L1 + lambda BCE, ``no_edge`` = L1 and no edge head. For ``no_edge`` the edge metrics are
computed from a soft edge map of the *predicted height* (``soft_edge_probability``: the same Sobel jump
passed through ``sigmoid((jump - threshold) / soft_edge_temperature_m)``), so all four rows of the table
measure the same thing: how well the reconstructed map's discontinuities match the truth.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, get_args

import cv2
import flax.linen as nn
import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import optax

from gaphl.core.modes import check_literals
from gaphl.sim.grid import CELL_SIZE_M, HEIGHTMAP_SHAPE, cell_centres_base_xy

Variant = Literal["ours", "only_dice", "only_bce", "no_edge"]
VARIANTS: tuple[str, ...] = get_args(Variant)
UNET_FORMAT_VERSION = 1
CONFIG_FILE = "unet_config.json"
PARAMS_FILE = "params.msgpack"


@dataclass(frozen=True)
class UNetConfig:
    """Network + normalization + edge-target settings; stored next to the weights."""

    features: tuple[int, ...] = (16, 32, 64)
    """Channels per U-Net level, finest first; len = number of levels (down-samplings = len - 1)."""
    variant: Variant = "ours"
    """Loss variant, one of VARIANTS; ``no_edge`` builds no edge head."""
    lambda_edge: float = 0.5
    """Weight of the edge loss (BCE and/or Dice) against the L1 height loss."""
    height_scale_m: float = 0.1
    """Input/output scale: normalized value = (height - frame centre) / height_scale_m;
    L1 is in these units."""
    default_centre_m: float = -0.9
    """Frame centre used when no cell of the raw map is valid (terrain_z - base_z standing on flat ground)."""
    edge_jump_threshold_m: float = 0.04
    """A cell is an edge when the Sobel-estimated height jump through it is >= this (metres)."""
    soft_edge_temperature_m: float = 0.005
    """Softness of the height-derived edge probability used for the ``no_edge`` variant's edge metrics."""
    height_edge_weight: float = 0.0
    """L1 height loss: an edge-target cell weighs 1 + this, the others 1 (weighted mean;
    0 = the paper's plain L1)."""
    level_channel: bool = False
    """Add the frame centre's absolute level, ``(centre - default_centre_m) / height_scale_m``, as a constant
    third input channel. The map is ``terrain_z - base_z``, so that level is (minus) the base height over the
    ground plus the camera's per-frame offset: centring alone hides it, and with it the network can weigh the
    base-height prior against the offset (issue #32). False = the centred map and mask only (the paper names
    no normalization)."""

    def __post_init__(self) -> None:
        check_literals(self)  # variant
        if len(self.features) < 1:
            raise ValueError("UNetConfig.features needs at least one level")

    @property
    def input_channels(self) -> int:
        """Channels of the network input: the centred map, the mask (and the level)."""
        return 3 if self.level_channel else 2

    @property
    def edge_head(self) -> bool:
        return self.variant != "no_edge"

    @property
    def padded_shape(self) -> tuple[int, int]:
        """Grid shape after zero padding to a multiple of 2 ** (levels - 1), e.g. (28, 20) for 3 levels."""
        m = 2 ** (len(self.features) - 1)
        return tuple(int(np.ceil(n / m) * m) for n in HEIGHTMAP_SHAPE)  # type: ignore[return-value]


# ----------------------------------------------------------------------------------------------------------
# Network
# ----------------------------------------------------------------------------------------------------------
def _pad_widths(config: UNetConfig) -> tuple[tuple[int, int], tuple[int, int]]:
    (px, py), (nx, ny) = config.padded_shape, HEIGHTMAP_SHAPE
    return ((px - nx) // 2, px - nx - (px - nx) // 2), ((py - ny) // 2, py - ny - (py - ny) // 2)


def normalize_input(raw_height_m: jax.Array, mask: jax.Array,
                    config: UNetConfig) -> tuple[jax.Array, jax.Array]:
    """Raw map + mask (B, 25, 17) -> network input (B, 25, 17, ``input_channels``) and the per-frame centre
    (B, 1, 1), metres.

    Holes (mask < 0.5, any value incl. NaN) become the constant 0 after centring.
    """
    valid = mask > 0.5
    raw = jnp.where(valid, raw_height_m, 0.0)
    count = jnp.sum(valid, axis=(1, 2), keepdims=True).astype(raw.dtype)
    centre = jnp.where(count > 0, jnp.sum(raw, axis=(1, 2), keepdims=True) / jnp.maximum(count, 1.0),
                       config.default_centre_m)
    x = jnp.where(valid, (raw - centre) / config.height_scale_m, 0.0)
    channels = [x, valid.astype(raw.dtype)]
    if config.level_channel:
        level = (centre - config.default_centre_m) / config.height_scale_m
        channels.append(jnp.broadcast_to(level, x.shape))
    return jnp.stack(channels, axis=-1), centre


class _ConvBlock(nn.Module):
    features: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = nn.relu(nn.Conv(self.features, (3, 3), padding="SAME")(x))
        return nn.relu(nn.Conv(self.features, (3, 3), padding="SAME")(x))


class UNet(nn.Module):
    """U-Net over the normalized (B, 25, 17, input_channels) input -> (height_norm (B, 25, 17),
    edge_logits (B, 25, 17))."""

    config: UNetConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        (pxl, pxh), (pyl, pyh) = _pad_widths(self.config)
        x = jnp.pad(x, ((0, 0), (pxl, pxh), (pyl, pyh), (0, 0)))
        feats = self.config.features
        skips = []
        for i, f in enumerate(feats):
            if i > 0:
                x = nn.relu(nn.Conv(f, (3, 3), strides=(2, 2), padding="SAME", name=f"down_{i}")(x))
            x = _ConvBlock(f, name=f"enc_{i}")(x)
            skips.append(x)
        for i in range(len(feats) - 2, -1, -1):
            x = jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)  # nearest up-sampling, export-friendly
            x = nn.relu(nn.Conv(feats[i], (3, 3), padding="SAME", name=f"up_{i}")(x))
            x = _ConvBlock(feats[i], name=f"dec_{i}")(jnp.concatenate([x, skips[i]], axis=-1))
        nx, ny = HEIGHTMAP_SHAPE
        height = nn.Conv(1, (1, 1), name="height_head")(x)[:, pxl:pxl + nx, pyl:pyl + ny, 0]
        if self.config.edge_head:
            edge = nn.Conv(1, (1, 1), name="edge_head")(x)[:, pxl:pxl + nx, pyl:pyl + ny, 0]
        else:
            edge = jnp.zeros_like(height)
        return height, edge


ApplyFn = Callable[[dict, jax.Array, jax.Array], tuple[jax.Array, jax.Array]]


def make_apply_fn(config: UNetConfig) -> ApplyFn:
    """``apply_fn(params, raw_height_m (B,25,17), mask (B,25,17)) -> (height_m (B,25,17), edge_logits
    (B,25,17))``.

    ``edge_logits`` is all zeros for the ``no_edge`` variant (use ``soft_edge_probability`` on the height).
    """
    model = UNet(config)

    def apply_fn(params: dict, raw_height_m: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
        x, centre = normalize_input(raw_height_m, mask, config)
        height_norm, edge_logits = model.apply({"params": params}, x)
        return centre + config.height_scale_m * height_norm, edge_logits

    return apply_fn


def init_params(config: UNetConfig, rng: jax.Array) -> dict:
    """Fresh parameters for ``config``."""
    dummy = jnp.zeros((1, *HEIGHTMAP_SHAPE, config.input_channels), jnp.float32)
    return UNet(config).init(rng, dummy)["params"]


# ----------------------------------------------------------------------------------------------------------
# Edge targets
# ----------------------------------------------------------------------------------------------------------
def sobel_jump_numpy(height_m: np.ndarray) -> np.ndarray:
    """OpenCV Sobel height-jump estimate, (..., 25, 17) -> same shape, metres (= d on
    both sides of a step d)."""
    h = np.asarray(height_m, np.float32)
    flat = h.reshape(-1, *h.shape[-2:])
    out = np.empty_like(flat)
    for i, m in enumerate(flat):
        gx = cv2.Sobel(m, cv2.CV_32F, 1, 0, ksize=3, borderType=cv2.BORDER_REPLICATE)
        gy = cv2.Sobel(m, cv2.CV_32F, 0, 1, ksize=3, borderType=cv2.BORDER_REPLICATE)
        out[i] = np.hypot(gx, gy) / 4.0
    return out.reshape(h.shape)


def edge_targets(gt_height_m: np.ndarray,
                 jump_threshold_m: float = UNetConfig.edge_jump_threshold_m) -> np.ndarray:
    """Binary edge target E_truth from the ground-truth map, (..., 25, 17) -> float32 {0, 1}, same shape."""
    if not np.all(np.isfinite(gt_height_m)):
        raise ValueError("edge_targets: the ground-truth height map contains NaN/inf; fix the dataset")
    return (sobel_jump_numpy(gt_height_m) >= jump_threshold_m).astype(np.float32)


def sobel_jump(height_m: jax.Array) -> jax.Array:
    """JAX twin of ``sobel_jump_numpy`` (replicated border), (B, 25, 17) -> (B, 25, 17) metres."""
    h = jnp.pad(height_m, ((0, 0), (1, 1), (1, 1)), mode="edge")
    nx, ny = height_m.shape[-2:]

    def s(i: int, j: int) -> jax.Array:
        return h[:, 1 + i:1 + i + nx, 1 + j:1 + j + ny]

    # d/d(iy) (OpenCV's dx: along columns) and d/d(ix), each with [1, 2, 1] smoothing across.
    g_col = (s(-1, 1) + 2 * s(0, 1) + s(1, 1)) - (s(-1, -1) + 2 * s(0, -1) + s(1, -1))
    g_row = (s(1, -1) + 2 * s(1, 0) + s(1, 1)) - (s(-1, -1) + 2 * s(-1, 0) + s(-1, 1))
    return jnp.sqrt(g_col**2 + g_row**2 + 1e-12) / 4.0


def soft_edge_probability(height_m: jax.Array, config: UNetConfig) -> jax.Array:
    """Edge probability of a (predicted) height map, (B, 25, 17) -> (B, 25, 17) in (0, 1)."""
    return jax.nn.sigmoid(
        (sobel_jump(height_m) - config.edge_jump_threshold_m) / config.soft_edge_temperature_m)


# ----------------------------------------------------------------------------------------------------------
# Losses and metrics
# ----------------------------------------------------------------------------------------------------------
def bce_with_logits(logits: jax.Array, targets: jax.Array) -> jax.Array:
    """Mean binary cross-entropy of logits against {0, 1} targets, any shape -> scalar
    (numerically stable)."""
    return jnp.mean(jnp.maximum(logits, 0.0) - logits * targets + jnp.log1p(jnp.exp(-jnp.abs(logits))))


def bce_probabilities(probs: jax.Array, targets: jax.Array, eps: float = 1e-7) -> jax.Array:
    """Mean BCE of probabilities (clipped to [eps, 1 - eps]) against targets -> scalar."""
    p = jnp.clip(probs, eps, 1.0 - eps)
    return -jnp.mean(targets * jnp.log(p) + (1.0 - targets) * jnp.log(1.0 - p))


def dice_from_sums(intersection: jax.Array, sum_probs: jax.Array, sum_targets: jax.Array,
                   smooth: float = 1.0) -> jax.Array:
    """Soft Dice loss from pooled sums: ``1 - (2 I + s) / (P + T + s)`` (any matching shapes)."""
    return 1.0 - (2.0 * intersection + smooth) / (sum_probs + sum_targets + smooth)


def dice_loss_probabilities(probs: jax.Array, targets: jax.Array, smooth: float = 1.0) -> jax.Array:
    """Soft Dice loss pooled over every element of the batch (frames and cells), any shape -> scalar.

    Pooling over the batch (as segmentation libraries do) keeps frames without any edge (flat ground) from
    dominating; ``smooth`` = 1 keeps an empty target with an empty prediction at loss 0 (never NaN).
    """
    return dice_from_sums(jnp.sum(probs * targets), jnp.sum(probs), jnp.sum(targets), smooth)


def dice_loss(logits: jax.Array, targets: jax.Array, smooth: float = 1.0) -> jax.Array:
    """Batch-pooled soft Dice loss of ``sigmoid(logits)`` against {0, 1} targets, any shape -> scalar."""
    return dice_loss_probabilities(jax.nn.sigmoid(logits), targets, smooth)


def unet_loss(height_m: jax.Array, edge_logits: jax.Array, gt_height_m: jax.Array, edge_target: jax.Array,
              *, lambda_edge: float, variant: str, height_scale_m: float,
              height_edge_weight: float = 0.0) -> tuple[jax.Array, dict]:
    """The paper's L_total for one batch, all (B, 25, 17) -> (scalar, {"l1", "bce", "dice"}).

    L1 is in normalized units (|error| / height_scale_m), a weighted mean with weight 1 +
    ``height_edge_weight`` on edge-target cells (0: the plain mean); the edge terms that enter depend on
    ``variant``.
    """
    if variant not in VARIANTS:
        raise ValueError(f"unet_loss: variant={variant!r}; expected one of {VARIANTS}")
    w = 1.0 + height_edge_weight * edge_target
    l1 = jnp.sum(w * jnp.abs(height_m - gt_height_m)) / jnp.sum(w) / height_scale_m
    bce = bce_with_logits(edge_logits, edge_target)
    dice = dice_loss(edge_logits, edge_target)
    edge = {"ours": bce + dice, "only_dice": dice, "only_bce": bce, "no_edge": jnp.zeros_like(l1)}[variant]
    return l1 + lambda_edge * edge, {"l1": l1, "bce": bce, "dice": dice}


def frame_metrics(height_m: jax.Array, edge_logits: jax.Array, gt_height_m: jax.Array, edge_target: jax.Array,
                  config: UNetConfig) -> dict[str, jax.Array]:
    """Per-frame test quantities, inputs (B, 25, 17) -> dict of (B,) arrays.

    ``mae_cm`` and ``bce`` are per-frame means; ``dice_intersection``, ``dice_sum_probs``,
    ``dice_sum_targets`` are per-frame sums, so the Dice of any set of frames is ``dice_from_sums`` of their
    totals. Edge probabilities come from the edge head, or (``no_edge``) from
    ``soft_edge_probability(height_m)``.
    """
    if config.edge_head:
        probs = jax.nn.sigmoid(edge_logits)
    else:
        probs = soft_edge_probability(height_m, config)
    p = jnp.clip(probs, 1e-7, 1.0 - 1e-7)
    bce = -jnp.mean(edge_target * jnp.log(p) + (1.0 - edge_target) * jnp.log(1.0 - p), axis=(1, 2))
    return {
        "mae_cm": 100.0 * jnp.mean(jnp.abs(height_m - gt_height_m), axis=(1, 2)),
        "bce": bce,
        "dice_intersection": jnp.sum(probs * edge_target, axis=(1, 2)),
        "dice_sum_probs": jnp.sum(probs, axis=(1, 2)),
        "dice_sum_targets": jnp.sum(edge_target, axis=(1, 2)),
    }


def make_metrics_fn(config: UNetConfig) -> Callable:
    """Jitted ``metrics(params, raw_height, mask, gt_height, edge_target) ->
    frame_metrics`` (all (B, 25, 17))."""
    apply_fn = make_apply_fn(config)

    @jax.jit
    def metrics(params, raw_height_m, mask, gt_height_m, edge_target):
        height, logits = apply_fn(params, raw_height_m, mask)
        return frame_metrics(height, logits, gt_height_m, edge_target, config)

    return metrics


# ----------------------------------------------------------------------------------------------------------
# Training step
# ----------------------------------------------------------------------------------------------------------
def make_train_step(config: UNetConfig, optimizer: optax.GradientTransformation) -> Callable:
    """Jitted ``step(params, opt_state, batch) -> (params, opt_state, loss, aux)``.

    ``batch``: dict of (B, 25, 17) float32 arrays ``raw_height``, ``mask``, ``gt_height``, ``edge_target``.
    """
    apply_fn = make_apply_fn(config)

    def loss_fn(params, batch):
        height, edge = apply_fn(params, batch["raw_height"], batch["mask"])
        return unet_loss(height, edge, batch["gt_height"], batch["edge_target"],
                         lambda_edge=config.lambda_edge,
                         variant=config.variant, height_scale_m=config.height_scale_m,
                         height_edge_weight=config.height_edge_weight)

    @jax.jit
    def step(params, opt_state, batch):
        (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, batch)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss, aux

    return step


# ----------------------------------------------------------------------------------------------------------
# Self-describing model folder
# ----------------------------------------------------------------------------------------------------------
def save_unet(path: str | os.PathLike, params: dict, config: UNetConfig, extra: dict | None = None) -> Path:
    """Write ``path/`` = {unet_config.json (config, normalization, format), params.msgpack} atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp", dir=path.parent))
    try:
        meta = {
            "format": "gaphl-unet",
            "format_version": UNET_FORMAT_VERSION,
            "config": dataclasses.asdict(config),
            "input": {"raw_height_m": list(HEIGHTMAP_SHAPE), "mask": list(HEIGHTMAP_SHAPE),
                      "cell_size_m": CELL_SIZE_M,
                      "value": "terrain_z - base_z (m); holes: mask 0, any value"},
            "normalization": {"centre": "mean of valid raw cells, default_centre_m if none",
                              "height_scale_m": config.height_scale_m,
                              "default_centre_m": config.default_centre_m,
                              "hole_fill_normalized": 0.0,
                              "level_channel": config.level_channel},
            "outputs": {"height_m": list(HEIGHTMAP_SHAPE), "edge_logits": list(HEIGHTMAP_SHAPE)},
            "extra": extra or {},
        }
        (tmp / CONFIG_FILE).write_text(json.dumps(meta, indent=2))
        (tmp / PARAMS_FILE).write_bytes(flax.serialization.to_bytes(jax.device_get(params)))
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def unet_camera(path: str | os.PathLike) -> dict | None:
    """The depth camera (``gaphl.perception.camera.CameraConfig`` fields) of the dataset a U-Net folder was
    trained on, as stage 03 recorded it in ``extra.camera``; None for synthetic data or a folder from before
    it was recorded."""
    meta = json.loads((Path(path) / CONFIG_FILE).read_text())
    return (meta.get("extra") or {}).get("camera")


def load_unet(path: str | os.PathLike) -> tuple[ApplyFn, dict, UNetConfig]:
    """Read a folder written by ``save_unet`` -> (apply_fn, params, config); clear errors on bad folders."""
    path = Path(path)
    cfg_file, params_file = path / CONFIG_FILE, path / PARAMS_FILE
    for f in (cfg_file, params_file):
        if not f.is_file():
            raise FileNotFoundError(f"U-Net folder {path}: missing {f.name}; re-run stage 03_train_unet "
                                    "(python -m gaphl.pipeline run --stage 03_train_unet --force) to "
                                    "regenerate it")
    try:
        meta = json.loads(cfg_file.read_text())
        if meta.get("format") != "gaphl-unet" or meta.get("format_version") != UNET_FORMAT_VERSION:
            raise ValueError(f"format {meta.get('format')!r} v{meta.get('format_version')!r}, "
                             f"expected 'gaphl-unet' v{UNET_FORMAT_VERSION}")
        raw_cfg = dict(meta["config"])
        raw_cfg["features"] = tuple(raw_cfg["features"])
        config = UNetConfig(**raw_cfg)
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise ValueError(
            f"U-Net folder {path}: corrupt {CONFIG_FILE} ({e}); re-run stage 03_train_unet") from e
    # shapes only (eval_shape): a real init runs every initializer op by op, seconds on the CPU per load
    template = jax.eval_shape(lambda: init_params(config, jax.random.PRNGKey(0)))
    try:
        params = flax.serialization.from_bytes(template, params_file.read_bytes())
    except Exception as e:  # msgpack raises several types
        raise ValueError(f"U-Net folder {path}: corrupt {PARAMS_FILE} ({type(e).__name__}: {e}); "
                         f"re-run stage 03_train_unet") from e

    def shapes(tree):
        return {jax.tree_util.keystr(k): np.shape(v) for k, v in jax.tree_util.tree_leaves_with_path(tree)}

    if shapes(params) != shapes(template):
        raise ValueError(f"U-Net folder {path}: {PARAMS_FILE} does not match the network of {CONFIG_FILE}; "
                         "re-run stage 03_train_unet")
    if not all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(params)):
        raise ValueError(f"U-Net folder {path}: {PARAMS_FILE} contains NaN/inf weights; retrain (stage 03)")
    return make_apply_fn(config), params, config


# ----------------------------------------------------------------------------------------------------------
# Synthetic frames (tests, smoke runs without a simulator)
# ----------------------------------------------------------------------------------------------------------
SYNTHETIC_TERRAIN_TYPES = ("flat", "gaps", "pyramid_stairs_up", "pyramid_stairs_down")


def synthetic_frames(rng: np.random.Generator, num_frames: int) -> dict[str, np.ndarray]:
    """Synthetic raw/GT height maps of stairs, gaps and flat ground, in the grid's conventions.

    Returns numpy arrays: ``gt_height`` / ``raw_height`` / ``mask`` (N, 25, 17) float32 (raw holes are NaN),
    ``terrain_type`` (N,) int index into SYNTHETIC_TERRAIN_TYPES, ``yaw_rad`` (N,) float32 = robot yaw
    relative to the stair/gap direction (0 = frontal, +-pi/2 = side-facing).
    Raw = GT + 1 cm white noise + a per-frame 1 cm bias, with two foot-shaped occlusions and 5 % dropout.
    """
    xy = cell_centres_base_xy()
    out = {k: np.zeros((num_frames, *HEIGHTMAP_SHAPE), np.float32)
           for k in ("gt_height", "raw_height", "mask")}
    types = rng.integers(0, len(SYNTHETIC_TERRAIN_TYPES), num_frames)
    yaws = np.zeros(num_frames, np.float32)
    for n in range(num_frames):
        kind = SYNTHETIC_TERRAIN_TYPES[types[n]]
        side = rng.random() < 0.3
        yaw = rng.uniform(-0.25, 0.25) + (np.sign(rng.uniform(-1, 1)) * np.pi / 2 if side else 0.0)
        yaws[n] = yaw
        u = xy[..., 0] * np.cos(yaw) + xy[..., 1] * np.sin(yaw) + rng.uniform(-0.3, 0.3)
        if kind == "flat":
            z = np.zeros(HEIGHTMAP_SHAPE)
        elif kind == "gaps":
            width_m = rng.uniform(0.1, 0.4)
            z = np.where(np.abs(u) < width_m / 2, -rng.uniform(0.3, 0.8), 0.0)
        else:
            step_m = rng.uniform(0.05, 0.2) * (1.0 if kind == "pyramid_stairs_up" else -1.0)
            z = step_m * np.floor(u / rng.uniform(0.25, 0.35))
        base_z = rng.uniform(0.85, 0.95)
        gt = (z - z[12, 8] - base_z).astype(np.float32)  # the robot stands on the cell under its base
        feet = np.array([[rng.uniform(-0.2, 0.2), 0.1], [rng.uniform(-0.2, 0.2), -0.1]])
        radius_m = rng.uniform(0.08, 0.15)
        occluded = np.zeros(HEIGHTMAP_SHAPE, bool)
        for f in feet:
            occluded |= np.sum((xy - f) ** 2, axis=-1) < radius_m**2
        occluded |= rng.random(HEIGHTMAP_SHAPE) < 0.05
        raw = gt + rng.normal(0, 0.01, HEIGHTMAP_SHAPE) + rng.normal(0, 0.01)
        out["gt_height"][n] = gt
        out["mask"][n] = (~occluded).astype(np.float32)
        out["raw_height"][n] = np.where(occluded, np.nan, raw)
    out["terrain_type"] = types.astype(np.int32)
    out["yaw_rad"] = yaws
    return out
