"""Jitted single-frame U-Net inference latency (median, p99) on the default JAX device; prints a table.

    .venv/bin/python bench/unet_latency.py                        # fresh weights, default + smoke sizes
    .venv/bin/python bench/unet_latency.py --unet-dir artifacts/paper/03_train_unet/latest/unet/ours

Times ``apply_fn(params, raw (B, 25, 17), mask (B, 25, 17)) -> height`` including the transfer of the inputs
(a new numpy frame every call, as on the robot) and ``block_until_ready``. The paper reports ~11 ms per frame
on a Jetson Orin NX (camera frame -> height map, incl. the depth -> raw-map step, which is not timed here).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import numpy as np
import tyro

from gaphl.perception import unet
from gaphl.sim.grid import HEIGHTMAP_SHAPE


@dataclasses.dataclass(frozen=True)
class Args:
    unet_dir: Path | None = None
    """A trained U-Net folder (save_unet); if unset, fresh weights of each --features size are timed."""
    features: tuple[str, ...] = ("16,32,64", "8,16", "32,64,128")
    """Network sizes to time with fresh weights (comma-separated channels per level)."""
    batch_sizes: tuple[int, ...] = (1,)
    """Frames per call (1 = the robot's single-frame case)."""
    repeats: int = 300
    """Timed calls per configuration (after 10 warm-up calls)."""


def time_one(apply_fn, params, batch: int, repeats: int) -> tuple[float, float, float]:
    """-> (median ms, p99 ms, compile s) of the jitted height head for ``batch`` frames."""
    f = jax.jit(lambda p, r, m: apply_fn(p, r, m)[0])
    rng = np.random.default_rng(0)
    raw = (-0.9 + 0.05 * rng.standard_normal((batch, *HEIGHTMAP_SHAPE))).astype(np.float32)
    mask = (rng.random((batch, *HEIGHTMAP_SHAPE)) > 0.2).astype(np.float32)
    t = time.perf_counter()
    f(params, raw, mask).block_until_ready()
    compile_s = time.perf_counter() - t
    for _ in range(10):
        f(params, raw, mask).block_until_ready()
    times = []
    for i in range(repeats):
        r = raw + np.float32(1e-4 * (i % 7))  # a new host frame every call
        t = time.perf_counter()
        f(params, r, mask).block_until_ready()
        times.append(1e3 * (time.perf_counter() - t))
    return float(np.median(times)), float(np.percentile(times, 99)), compile_s


def main(args: Args) -> None:
    models = []
    if args.unet_dir is not None:
        apply_fn, params, config = unet.load_unet(args.unet_dir)
        models.append((f"{args.unet_dir} {list(config.features)}", apply_fn, params))
    else:
        for spec in args.features:
            config = unet.UNetConfig(features=tuple(int(c) for c in spec.split(",")))
            models.append((f"fresh {list(config.features)}", unet.make_apply_fn(config),
                           unet.init_params(config, jax.random.PRNGKey(0))))
    device = jax.devices()[0]
    print(f"device: {device.platform} ({device.device_kind}), jax {jax.__version__}")
    print("| model | params | batch | median ms | p99 ms | compile s |\n| --- | --- | --- | --- "
          "| --- | --- |")
    for name, apply_fn, params in models:
        n_params = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(params))
        for b in args.batch_sizes:
            med, p99, comp = time_one(apply_fn, params, b, args.repeats)
            print(f"| {name} | {n_params} | {b} | {med:.3f} | {p99:.3f} | {comp:.1f} |")
    print("paper: ~11 ms per frame on a Jetson Orin NX (depth frame -> height map)")


if __name__ == "__main__":
    main(tyro.cli(Args))
