"""Stage 05 end to end on smoke artifacts: a random-weight policy folder and U-Net folder
-> bundle + sim2sim."""

import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gaphl.deploy import bundle as B
from gaphl.perception import unet
from gaphl.rl import checkpoint, networks

pytestmark = pytest.mark.slow  # ~2 min on the 2-core CI CPU (one export + two short sim2sim episodes)

ROOT = Path(__file__).resolve().parents[1]
HISTORY = 3


def write_smoke_policy(folder: Path, seed: int = 0) -> Path:
    """A tiny random student/teacher policy folder with a non-trivial normalizer (o_his = HISTORY x 106)."""
    net_cfg = networks.NetworkConfig(pri_encoder_hidden=(16,), pro_encoder_hidden=(32,),
                                     per_encoder_hidden=(16,),
                                     head_hidden=(32,), critic_hidden=(8,), pri_latent_dim=8,
                                     per_latent_dim=8)
    dims = {"o_pro": 106, "o_pro_noisy": 106, "o_pri": 74, "height_gt": 425, "height_noisy": 425,
            "o_his": HISTORY * 106}
    params = networks.init_params(net_cfg, {k: jnp.zeros((d,)) for k, d in dims.items()},
                                  jax.random.key(seed))
    rng = np.random.default_rng(seed)
    mean = {k: (0.1 * rng.normal(size=d)).astype(np.float32) for k, d in dims.items()}
    mean["height_gt"] = mean["height_noisy"] = np.full(425, -0.85, np.float32)
    std = {k: (0.5 + rng.random(d)).astype(np.float32) for k, d in dims.items()}
    return checkpoint.write_policy(folder, params, mean, std, net_cfg, method="sts", obs_clip=10.0)


def write_smoke_unet(folder: Path, seed: int = 0) -> Path:
    cfg = unet.UNetConfig(features=(8, 16))
    camera = {"width_px": 16, "height_px": 8}  # what stage 03 copies from the dataset; stage 05 must use it
    return unet.save_unet(folder, unet.init_params(cfg, jax.random.key(seed)), cfg, {"camera": camera})


@pytest.fixture(scope="module")
def stage_out(tmp_path_factory):
    root = tmp_path_factory.mktemp("stage05")
    write_smoke_policy(root / "policies" / "sts")
    write_smoke_unet(root / "unet" / "ours")
    out = root / "out"
    cmd = [sys.executable, str(ROOT / "stages" / "05_export_deploy.py"), "--out-dir", str(out),
           "--policies-dir", str(root / "policies"), "--unet-dir", str(root / "unet"), "--parity-rows", "2",
           "--sim-duration-s", "1.0", "--recorded-ticks", "3"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return out


def test_stage_writes_a_valid_bundle(stage_out):
    cfg = B.load_bundle(stage_out / "deploy")
    assert cfg.history_length == HISTORY and cfg.camera_width_px == 16
    for rel in cfg.onnx_files + ("build_trt.sh", "checksums.sha256", "deploy.json"):
        assert (stage_out / "deploy" / rel).is_file()
    assert {"config.json", "metrics.json", "sim2sim.json"} <= {p.name for p in stage_out.iterdir()}


def test_stage_parity_metrics_within_tolerance(stage_out):
    m = json.loads((stage_out / "metrics.json").read_text())
    assert m["policy_fp32_max_abs_err"] <= 1e-5 and m["unet_fp32_max_abs_err"] <= 1e-5
    for net in ("policy", "unet"):  # the bound the stage checked: 1e-5 + 1e-4 x the largest |output|
        assert 1e-5 < m[f"{net}_fp32_tolerance"] < 1e-5 + 1e-4 * 10.0, m
    assert m["policy_fp32_vs_checkpoint_max_abs_err"] <= 1e-5
    assert m["recorded_policy_fp32_vs_jax_max_abs_err"] <= 1e-5
    assert m["recorded_unet_fp32_vs_jax_max_abs_err"] <= 1e-5
    assert m["recorded_ticks"] == 3
    assert 0 < m["policy_fp16_max_abs_err"] <= 5e-2


def test_stage_sim2sim_ran_both_courses(stage_out):
    s = json.loads((stage_out / "sim2sim.json").read_text())
    assert set(s["results"]) == {"flat", "stairs"}
    # latencies: run_info (unhashed)
    timing = json.loads((stage_out / "run_info" / "timing.json").read_text())
    for course, r in s["results"].items():
        assert 1 <= r["num_ticks"] <= 50 and np.isfinite(r["distance_m"])
        assert not any("latency" in k for k in r)
        assert timing[f"sim2sim_{course}"]["tick_latency_ms_mean"] > 0
