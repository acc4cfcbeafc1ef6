"""Stage 05: Jetson-ready export of the student policy and the U-Net height head, plus a sim-to-sim check.

Inputs:  ``--policies-dir`` = stage 01's ``policies/`` (``<method>/`` read by
         gaphl.rl.checkpoint.load_policy),
         ``--unet-dir`` = stage 03's ``unet/`` (``<variant>/`` read by gaphl.perception.unet.load_unet).
Outputs (under ``--out-dir``):
  ``deploy/``        the bundle: policy.onnx, policy_fp16.onnx, unet.onnx, unet_fp16.onnx (opset 17, batch 1,
                     normalization inside the policy graph, fp32 I/O), deploy.json (gaphl.deploy.bundle:
                     the config, ``tensors`` = every ONNX input and output with name, shape, dtype, meaning
                     and the action layout, and the checksums), checksums.sha256, build_trt.sh (trtexec
                     commands for the Jetson Orin); all files 0644 (0755 build_trt.sh): the bundle is copied
                     to the robot by others
  ``sim2sim.json``   per course (flat, 15 cm stairs): distance walked, fall (runtime latency: run_info/)
  ``config.json``, ``metrics.json``  (parity errors fp32 vs JAX and fp16 vs fp32, sim-to-sim summary)

Values that crossed a stage come from the inputs, not from flags: the action scale and PD gains from the
policy folder's ``env_config`` (stage 01), the depth camera from the U-Net folder (stage 03, which copied it
from the dataset of stage 02). An existing ``deploy`` dir is replaced whole (no stale file survives beside the
checksums).

Parity inputs: observations sampled from the policy's own normalizer statistics (mean + std * N(0, 1)) and
U-Net frames from ``gaphl.perception.unet.synthetic_frames``; after sim-to-sim, the inputs the runtime
actually fed on the first ticks are checked again against the JAX policy (``recorded_*`` metrics).
"""

from __future__ import annotations

# isort: off
import gaphl.core.quiet_mjx  # noqa: F401  (first: drops mujoco.mjx's "Failed to import warp" lines)
# isort: on

import dataclasses
import json
import os
import time
from pathlib import Path

import jax
import numpy as np

from gaphl.core import stage_io as sio
from gaphl.deploy import export, runtime, sim2sim
from gaphl.perception import camera, unet
from gaphl.rl import recipes
from gaphl.rl.checkpoint import load_policy


@dataclasses.dataclass(frozen=True)
class Args:
    out_dir: Path
    """Output folder (the runner's temp dir)."""
    policies_dir: Path | None = None
    """Stage 01's policies/ folder."""
    unet_dir: Path | None = None
    """Stage 03's unet/ folder."""
    method: str = "sts"
    """Which policy folder (policies/<method>) to export: the deployable student."""
    unet_variant: str = "ours"
    """Which U-Net folder (unet/<variant>) to export (height head only)."""
    parity_rows: int = 8
    """Number of sampled inputs per network for the ONNX-vs-JAX parity check."""
    sim_courses: tuple[str, ...] = ("flat", "stairs")
    """Sim-to-sim courses (gaphl.deploy.sim2sim.COURSES)."""
    sim_duration_s: float = 10.0
    """Sim-to-sim episode length per course."""
    sim_command_vx_m_s: float = 0.5
    """Forward velocity command of the sim-to-sim episodes."""
    sim_heading_hold_per_s: float = 0.0
    """0: the yaw rate held at 0 (stage 04's fixed commands); > 0: the spawn heading held with this gain
    (sim2sim.Sim2SimConfig.heading_hold_per_s; the walking recipes' heading commands: 0.5)."""
    recorded_ticks: int = 8
    """Ticks of the first sim-to-sim episode whose runtime inputs are re-checked against JAX."""
    seed: int = 0
    """RNG seed of the parity inputs."""


def main(args: Args) -> None:
    run_cmd = sio.rerun_command("05_export_deploy")
    sio.require(args.policies_dir is not None and args.unet_dir is not None,
                "stage 05 needs --policies-dir (stage 01's policies/) and --unet-dir (stage 03's unet/)",
                fix=run_cmd)
    out = args.out_dir
    out.mkdir(parents=True, exist_ok=True)
    bundle_dir = sio.fresh_output_dir(out / "deploy")
    rng = np.random.default_rng(args.seed)

    # ---- load inputs -------------------------------------------------------------------------------
    policy_path = args.policies_dir / args.method
    unet_path = args.unet_dir / args.unet_variant
    policy = sio.load_input(load_policy, policy_path, "01_train_teacher_student")
    apply_unet, unet_params, unet_cfg = sio.load_input(unet.load_unet, unet_path, "03_train_unet")
    history_length = int(policy.config["history_length"])
    env_cfg = recipes.policy_env_config(policy.config)  # the MDP stage 01 trained in (gains, action scale)
    cfg = export.default_deploy_config(
        pd_gains=env_cfg.pd_gains,
        history_length=history_length,
        action_scale_rad=env_cfg.action_scale_rad,
        source_policy=f"{policy_path.name} iteration {policy.config.get('iteration', '?')}",
        source_unet=f"{unet_path.name} features {list(unet_cfg.features)}",
        camera_config=camera.CameraConfig(**(unet.unet_camera(unet_path) or {})),
        gait_action_enabled=args.method != "sts_nogait",
        gait_clock_observed=args.method != "sts_nogait",
    )

    # ---- export (normalization baked into the graph) -----------------------------------------------
    obs_keys = export.POLICY_INPUT_OBS_KEYS
    policy_fn = export.normalized(policy.student_from_normalized, export.POLICY_INPUT_NAMES,
                                  {k: policy.obs_mean[v] for k, v in obs_keys.items()},
                                  {k: policy.obs_std[v] for k, v in obs_keys.items()})
    unet_fn = export.unet_height_fn(apply_unet, unet_params)
    policy_inputs = {
        k: (policy.obs_mean[v]
            + policy.obs_std[v] * rng.normal(size=(args.parity_rows, policy.obs_mean[v].size))
            ).astype(np.float32) for k, v in obs_keys.items()}
    frames = unet.synthetic_frames(rng, args.parity_rows)
    raw_height = np.nan_to_num(frames["raw_height"], nan=0.0).astype(np.float32)  # holes: 0
    unet_inputs = {"raw_height_m": raw_height, "mask": frames["mask"].astype(np.float32)}
    t0 = time.time()
    sio.compiling("the ONNX export and parity checks (policy + U-Net)", "15 s")
    metrics = export.export_bundle(bundle_dir, cfg, policy_fn, unet_fn, policy_inputs, unet_inputs)
    # The JAX reference of record: the checkpoint's own raw-observation student (no export wrapper).
    ref = jax.jit(lambda a, b, c: policy.student({"o_his": a, "height_noisy": b, "o_pro_noisy": c}))
    (y,) = export.run_onnx(bundle_dir / cfg.policy_onnx, {k: v[:1] for k, v in policy_inputs.items()})
    metrics["policy_fp32_vs_checkpoint_max_abs_err"] = float(np.max(np.abs(
        y - np.asarray(ref(*[policy_inputs[k][:1] for k in export.POLICY_INPUT_NAMES])))))
    timing = {"export_s": time.time() - t0}
    print(f"exported to {bundle_dir}: " + json.dumps(metrics), flush=True)

    # ---- sim-to-sim ---------------------------------------------------------------------------------
    rt = runtime.DeployRuntime(bundle_dir)
    results = {}
    recorded = None
    for course in args.sim_courses:
        sim_cfg = sim2sim.Sim2SimConfig(course=course, duration_s=args.sim_duration_s,
                                        command=(args.sim_command_vx_m_s, 0.0, 0.0),
                                        heading_hold_per_s=args.sim_heading_hold_per_s)
        res, rec = sim2sim.run_episode(rt, sim_cfg, record_ticks=args.recorded_ticks if recorded is None
                                       else 0)
        recorded = recorded or rec
        # timings: run_info
        results[course] = {k: v for k, v in res.to_json_dict().items() if "latency" not in k}
        timing[f"sim2sim_{course}"] = {k: v for k, v in res.to_json_dict().items() if "latency" in k}
        print(f"sim2sim {course}: " + json.dumps(res.to_json_dict()), flush=True)
    if recorded:
        feeds = {k: np.stack([r[k] for r in recorded]) for k in export.POLICY_INPUT_NAMES}
        got = np.stack([r["action"] for r in recorded])
        want = np.asarray(ref(*[feeds[k] for k in export.POLICY_INPUT_NAMES]))
        metrics["recorded_policy_fp32_vs_jax_max_abs_err"] = float(np.max(np.abs(got - want)))
        h_got = np.stack([r["height_m"] for r in recorded])
        h_want = np.asarray(jax.jit(unet_fn)(np.stack([r["raw_height_m"] for r in recorded]),
                                             np.stack([r["mask"] for r in recorded]).astype(np.float32)))
        metrics["recorded_unet_fp32_vs_jax_max_abs_err"] = float(np.max(np.abs(h_got - h_want)))
        metrics["recorded_ticks"] = len(recorded)

    # ---- outputs ------------------------------------------------------------------------------------
    sim_doc = {"policy": policy_path.name, "unet": unet_path.name, "command_vx_m_s": args.sim_command_vx_m_s,
               "duration_s": args.sim_duration_s, "heading_hold_per_s": args.sim_heading_hold_per_s,
               "results": results}
    sio.write_json(out / "sim2sim.json", sim_doc)
    sio.write_config(out, args)
    sio.write_metrics(out, metrics | {"sim2sim": results})
    sio.write_run_info(out, "timing", timing)
    for path in sorted(bundle_dir.rglob("*")):  # world-readable: the bundle is copied to the robot by others
        os.chmod(path, 0o755 if path.is_dir() or path.suffix == ".sh" else 0o644)
    print(f"deploy bundle: {bundle_dir} (deploy.json: config, tensors with the action layout, checksums)",
          flush=True)


if __name__ == "__main__":
    sio.run(main, Args)
