"""Per-tick latency of the deploy runtime (depth -> raw map -> U-Net -> policy -> gait -> PD targets) on this
CPU.

    python bench/deploy_latency.py --bundle-dir <stage 05 out>/deploy [--precision fp32|fp16] [--ticks 500]

Feeds a flat-ground depth frame at the bundle's resolution and a standing proprioception; prints mean, p50,
p99 and max per-tick wall time and the split (height map + U-Net vs policy). A tick must fit 20 ms (50 Hz).
Writes the numbers as JSON to --out-json when given.
"""

from __future__ import annotations

import dataclasses
import json
import platform
from pathlib import Path

import numpy as np
import tyro

from gaphl.deploy import runtime


@dataclasses.dataclass(frozen=True)
class Args:
    bundle_dir: Path
    """A deploy bundle (stage 05's deploy/)."""
    precision: str = "fp32"
    """fp32 or fp16 ONNX files."""
    ticks: int = 500
    """Timed ticks (after 20 warm-up ticks)."""
    threads: int = 1
    """onnxruntime intra-op threads."""
    out_json: Path | None = None
    """Optional output file for the numbers."""


def main(args: Args) -> None:
    rt = runtime.DeployRuntime(args.bundle_dir, precision=args.precision, num_threads=args.threads)
    cfg = rt.cfg
    depth = np.full((cfg.camera_height_px, cfg.camera_width_px), 0.75, np.float32)
    pro = runtime.Proprio(command=np.array([0.5, 0.0, 0.0]), base_ang_vel_rad_s=np.zeros(3),
                          base_quat_wxyz=np.array([1.0, 0.0, 0.0, 0.0]),
                          joint_pos_rad=np.asarray(cfg.default_pose_rad), joint_vel_rad_s=np.zeros(31))
    for _ in range(20):
        rt.step(depth, pro)
    parts = {"total": [], "heightmap_unet": [], "policy": []}
    for _ in range(args.ticks):
        t = rt.step(depth, pro).timings_s
        for k in parts:
            parts[k].append(t[k] * 1e3)
    res = {"precision": args.precision, "threads": args.threads, "ticks": args.ticks,
           "camera_px": [cfg.camera_width_px, cfg.camera_height_px], "cpu": platform.processor()
           or platform.machine()}
    for k, v in parts.items():
        a = np.asarray(v)
        res[k + "_ms"] = {"mean": float(a.mean()), "p50": float(np.percentile(a, 50)),
                          "p99": float(np.percentile(a, 99)), "max": float(a.max())}
    print(json.dumps(res, indent=2))
    if args.out_json is not None:
        args.out_json.write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main(tyro.cli(Args))
