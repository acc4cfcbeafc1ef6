"""jax2onnx export for Jetson Orin (TensorRT 8.6 / 10 on JetPack 6): fixed batch 1, opset 17, fp16 variant.

Choices (documented in deploy.json and the ONNX metadata):

- **Opset 17.** TensorRT 8.6 (JetPack 6.0) parses opsets 9-17, TensorRT 10.x (JetPack 6.1/6.2) up to 20;
  17 is the newest opset both accept. The graphs use only Gemm/MatMul, Add/Sub/Mul/Div, Elu/Relu, Conv,
  MaxPool, Resize, Concat, Slice, Reshape, Transpose, Cast: all natively supported by TensorRT.
- **Fixed batch 1.** The robot runs one observation per tick; static shapes let TensorRT pick kernels
  ahead of time and avoid optimization profiles.
- **Normalization in the graph.** ``(x - mean) / std`` of the training observation normalizer is traced
  into the policy graph as constants, so the runtime feeds raw (scaled) observations.
- **fp16 variant.** :func:`convert_float16` rewrites weights and activations to float16 and keeps the
  graph I/O float32 (a Cast after each input and before each output), so the runtime code is the same
  for both. ``Resize`` scales/roi stay float32 (the ONNX spec requires it). On the Jetson one can equally
  build an fp16 engine from the fp32 ONNX with ``trtexec --fp16`` (what build_trt.sh does for the fp32
  files); the fp16 ONNX exists so that the fp16 error is measured here, on the CPU, with onnxruntime.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import onnx
from jax2onnx import to_onnx
from onnx import TensorProto, helper, numpy_helper

from gaphl.core.fileio import write_atomic, write_text_atomic

ONNX_OPSET = 17
"""Newest opset parsed by both TensorRT 8.6 and TensorRT 10 (JetPack 6.x)."""
NORM_STD_FLOOR = 1e-2
"""Lower bound on the normalizer std baked into the graph (keeps fp16 activations finite)."""


def _save_onnx(model: onnx.ModelProto, path: Path) -> Path:
    return write_atomic(path, lambda tmp: onnx.save_model(model, tmp))


def set_metadata(model: onnx.ModelProto, metadata: Mapping[str, str]) -> onnx.ModelProto:
    """Replace the model's ``metadata_props`` by ``metadata`` (str -> str), in place; returns the model."""
    del model.metadata_props[:]
    for k, v in metadata.items():
        if not isinstance(v, str):
            raise TypeError(f"ONNX metadata value for {k!r} must be a str (json.dumps it), got "
                            f"{type(v).__name__}")
        entry = model.metadata_props.add()
        entry.key, entry.value = k, v
    return model


def get_metadata(model: onnx.ModelProto) -> dict[str, str]:
    """The model's ``metadata_props`` as a dict."""
    return {p.key: p.value for p in model.metadata_props}


def export_function(
    fn: Callable[..., jax.Array | tuple[jax.Array, ...]],
    input_shapes: Mapping[str, Sequence[int]],
    output_names: Sequence[str],
    model_name: str,
    metadata: Mapping[str, str] | None = None,
    opset: int = ONNX_OPSET,
) -> onnx.ModelProto:
    """Trace a JAX function of float32 arrays (positional, in ``input_shapes`` order) into a checked ONNX
    model.

    Shapes are static (include the batch dimension 1). Parameters closed over by ``fn`` become initializers.
    """
    specs = [jax.ShapeDtypeStruct(tuple(s), jnp.float32) for s in input_shapes.values()]
    model = to_onnx(
        fn, specs, model_name=model_name, opset=opset,
        input_names=list(input_shapes), output_names=list(output_names),
    )
    model.producer_name = "gaphl"
    model.graph.name = model_name
    set_metadata(model, dict(metadata or {}))
    onnx.checker.check_model(model, full_check=True)
    return model


def normalized(
    fn: Callable[..., jax.Array],
    input_names: Sequence[str],
    obs_mean: Mapping[str, np.ndarray] | None,
    obs_std: Mapping[str, np.ndarray] | None,
    obs_clip: float | None = None,
) -> Callable[..., jax.Array]:
    """Wrap ``fn(*normalized_inputs)`` so it takes raw inputs:
    ``x_i -> clip((x_i - mean_i) * (1 / max(std_i, floor)), +-obs_clip)`` (brax running_statistics.normalize).

    Inputs without an entry in ``obs_mean`` pass through unchanged. Means/stds are (D,) per input name.
    """
    obs_mean, obs_std = dict(obs_mean or {}), dict(obs_std or {})
    consts = {}
    for name in input_names:
        if name in obs_mean:
            mean = np.asarray(obs_mean[name], np.float32)
            inv = 1.0 / np.maximum(np.asarray(obs_std[name], np.float32), NORM_STD_FLOOR)
            if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(inv))):
                raise ValueError(f"normalizer for {name!r} contains NaN/inf; the policy "
                                 "checkpoint is corrupt")
            consts[name] = (mean, inv)

    def wrapped(*xs: jax.Array) -> jax.Array:
        ys = [(x - consts[n][0]) * consts[n][1] if n in consts else x
              for n, x in zip(input_names, xs, strict=True)]
        if obs_clip is not None:
            ys = [jnp.clip(y, -obs_clip, obs_clip) if n in consts else y
                  for n, y in zip(input_names, ys, strict=True)]
        return fn(*ys)

    return wrapped


# Inputs of these ops (by index) that the ONNX spec requires to be float32 whatever T is.
_KEEP_FLOAT32_INPUTS = {"Resize": (1, 2), "Upsample": (1,)}


def convert_float16(model: onnx.ModelProto) -> onnx.ModelProto:
    """fp16 copy of a float32 model with float32 graph I/O.

    Float initializers and Constant tensors become float16 (except Resize roi/scales), ``Cast(to=FLOAT)``
    becomes ``Cast(to=FLOAT16)``, a Cast(fp32->fp16) follows each float input and a Cast(fp16->fp32)
    precedes each float output. Intermediate value_info is dropped and re-inferred.
    """
    m = onnx.ModelProto()
    m.CopyFrom(model)
    g = m.graph
    keep32 = set()
    for node in g.node:
        for idx in _KEEP_FLOAT32_INPUTS.get(node.op_type, ()):
            if idx < len(node.input) and node.input[idx]:
                keep32.add(node.input[idx])
    for init in g.initializer:
        if init.data_type == TensorProto.FLOAT and init.name not in keep32:
            init.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(init).astype(np.float16), init.name))
    for node in g.node:
        if node.op_type == "Constant" and node.output[0] not in keep32:
            for attr in node.attribute:
                if attr.name == "value" and attr.t.data_type == TensorProto.FLOAT:
                    attr.t.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(attr.t).astype(np.float16),
                                                            attr.t.name))
        if node.op_type == "Cast":
            for attr in node.attribute:
                if attr.name == "to" and attr.i == TensorProto.FLOAT and node.output[0] not in keep32:
                    attr.i = TensorProto.FLOAT16
    # I/O casts.
    rename: dict[str, str] = {}
    head: list[onnx.NodeProto] = []
    for inp in g.input:
        if inp.type.tensor_type.elem_type == TensorProto.FLOAT:
            rename[inp.name] = f"{inp.name}__fp16"
            head.append(helper.make_node("Cast", [inp.name], [rename[inp.name]], to=TensorProto.FLOAT16,
                                         name=f"cast_in_{inp.name}"))
    for node in g.node:
        for i, name in enumerate(node.input):
            if name in rename:
                node.input[i] = rename[name]
    tail: list[onnx.NodeProto] = []
    for out in g.output:
        if out.type.tensor_type.elem_type == TensorProto.FLOAT:
            internal = f"{out.name}__fp16"
            for node in g.node:
                for i, name in enumerate(node.output):
                    if name == out.name:
                        node.output[i] = internal
                for i, name in enumerate(node.input):
                    if name == out.name:
                        node.input[i] = internal
            src = rename.get(out.name, internal)  # an output that is directly an input
            tail.append(helper.make_node("Cast", [src], [out.name], to=TensorProto.FLOAT,
                                         name=f"cast_out_{out.name}"))
    nodes = head + list(g.node) + tail
    del g.node[:]
    g.node.extend(nodes)
    del g.value_info[:]
    m = onnx.shape_inference.infer_shapes(m, strict_mode=True)
    onnx.checker.check_model(m, full_check=True)
    return m


def save_model(model: onnx.ModelProto, path: str | os.PathLike) -> Path:
    """Save to ``path`` via a temp file + rename (a single self-contained .onnx; our nets are < 2 GB)."""
    return _save_onnx(model, Path(path))


def op_types(model: onnx.ModelProto) -> set[str]:
    """The set of op types in the top-level graph."""
    return {n.op_type for n in model.graph.node}


def run_onnx(model: onnx.ModelProto | str | os.PathLike,
             inputs: Mapping[str, np.ndarray]) -> list[np.ndarray]:
    """Run a model on CPU with onnxruntime (inputs float32 by name); returns the outputs in graph order."""
    import onnxruntime as ort

    data = model.SerializeToString() if isinstance(model, onnx.ModelProto) else str(model)
    sess = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    return sess.run(None, {k: np.asarray(v, np.float32) for k, v in inputs.items()})


def build_trt_script(onnx_files: Sequence[str], fp16_from_fp32: Sequence[str] = ()) -> str:
    """A bash script with one ``trtexec`` call per ONNX file (engines next to the bundle, ``*.engine``).

    Files named in ``fp16_from_fp32`` additionally get an fp16 engine built from the fp32 graph
    (``--fp16``, the usual Jetson path).
    """
    lines = [
        "#!/usr/bin/env bash",
        "# Build TensorRT engines on the Jetson Orin (JetPack 6: TensorRT 8.6 or 10.x). Run inside the "
        "bundle folder.",
        "# Batch size is fixed to 1 in the ONNX graphs, so no optimization profiles are needed.",
        "set -euo pipefail",
        'cd "$(dirname "$0")"',
        'TRTEXEC="${TRTEXEC:-/usr/src/tensorrt/bin/trtexec}"',
        "sha256sum -c checksums.sha256",
    ]
    for f in onnx_files:
        stem = Path(f).stem
        lines.append(f'"$TRTEXEC" --onnx={f} --saveEngine={stem}.engine --skipInference')
    for f in fp16_from_fp32:
        stem = Path(f).stem
        lines.append(f'"$TRTEXEC" --onnx={f} --saveEngine={stem}_trtfp16.engine --fp16 --skipInference')
    lines.append('echo "engines written: $(ls *.engine)"')
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------------------
# The bundle
# ---------------------------------------------------------------------------------------------------------
POLICY_INPUT_NAMES = ("o_his", "height", "o_pro")
POLICY_OUTPUT_NAMES = ("action",)
UNET_INPUT_NAMES = ("raw_height_m", "mask")
UNET_OUTPUT_NAMES = ("height_m",)
FP32_PARITY_TOLERANCE_ABS = 1e-5
"""ONNX fp32 vs JAX, max |difference| on the recorded inputs (actions and metres): this plus
``FP32_PARITY_TOLERANCE_REL`` x the largest |output| of those rows."""
FP32_PARITY_TOLERANCE_REL = 1e-4
"""Two float32 implementations of the same convolution sum in another order: their difference grows with the
outputs' magnitude and the terms summed (the paper-size U-Net, features 16/32/64, 1.5 m heights: 4.1e-5 m
between XLA and onnxruntime; the smoke U-Net under 1e-5). About 800 float32 epsilons; an export bug (a
wrong layout, op or weight) shows as 1e-2 and more."""
FP16_TOLERANCE_ABS = 5e-2
"""fp16 ONNX vs fp32 ONNX on the recorded inputs: actions (policy space, ~[-1, 1]) and height (m)."""


def default_deploy_config(
    history_length: int,
    action_scale_rad: Sequence[float] | float,
    o_pro_segment_scales: Sequence[float] | None = None,
    source_policy: str = "",
    source_unet: str = "",
    camera_config=None,
    gait_config=None,
    fp16_tolerance_abs: float = FP16_TOLERANCE_ABS,
    gait_action_enabled: bool = True,
    gait_clock_observed: bool = True,
    pd_gains: str = "stiff",
):
    """DeployConfig from the robot constants, gaphl.perception.camera and gaphl.sim.gait defaults (or the
    given configs); ``pd_gains`` names the gain table the policy was trained with (EnvConfig.pd_gains)."""
    from gaphl.deploy.bundle import DeployConfig
    from gaphl.perception import camera
    from gaphl.sim import grid
    from gaphl.sim.gait import GaitConfig
    from gaphl.sim.observations import O_PRO_LAYOUT as O_PRO_SEGMENTS
    from gaphl.sim.robot import constants as rc

    cam_cfg = camera_config or camera.CameraConfig()
    intr = camera.intrinsics_from_config(cam_cfg)
    gait = gait_config or GaitConfig()
    n = rc.NUM_JOINTS
    scale = np.broadcast_to(np.asarray(action_scale_rad, np.float64), (n,))
    seg_scales = tuple(float(s) for s in (o_pro_segment_scales or [1.0] * len(O_PRO_SEGMENTS)))
    cam_pos = (0.0, 0.0, -float(rc.DEPTH_CAMERA_BELOW_BASE_M))
    tup = lambda a: tuple(float(x) for x in np.asarray(a).reshape(-1))
    return DeployConfig(
        joint_names=tuple(rc.JOINT_NAMES),
        default_pose_rad=tup(rc.DEFAULT_POSE_RAD),
        kp_nm_per_rad=tup(rc.pd_gains(pd_gains)[0]),
        kd_nm_s_per_rad=tup(rc.pd_gains(pd_gains)[1]),
        torque_limit_nm=tup(rc.TORQUE_LIMIT_NM),
        action_scale_rad=tup(scale),
        ctrl_dt_s=float(rc.CTRL_DT_S),
        pd_dt_s=float(rc.PHYSICS_DT_S),
        gait_nominal_frequency_hz=gait.nominal_frequency_hz,
        gait_frequency_scale_hz=gait.frequency_scale_hz,
        gait_frequency_min_hz=gait.frequency_min_hz,
        gait_frequency_max_hz=gait.frequency_max_hz,
        gait_filter_window=int(gait.filter_window),
        gait_action_enabled=bool(gait_action_enabled),
        gait_clock_observed=bool(gait_clock_observed),
        history_length=int(history_length),
        o_pro_segment_names=tuple(name for name, _ in O_PRO_SEGMENTS),
        o_pro_segment_sizes=tuple(size for _, size in O_PRO_SEGMENTS),
        o_pro_segment_scales=seg_scales,
        observation_normalization="in_graph",
        heightmap_shape=tuple(grid.HEIGHTMAP_SHAPE),
        heightmap_cell_size_m=float(grid.CELL_SIZE_M),
        camera_width_px=intr.width_px,
        camera_height_px=intr.height_px,
        camera_fx_px=float(intr.fx_px),
        camera_fy_px=float(intr.fy_px),
        camera_cx_px=float(intr.cx_px),
        camera_cy_px=float(intr.cy_px),
        camera_min_depth_m=float(cam_cfg.min_depth_m),
        camera_max_depth_m=float(cam_cfg.max_depth_m),
        camera_carve_below_camera_m=float(intr.carve_below_camera_m),
        camera_pos_in_base_m=cam_pos,
        camera_rot_in_base=tup(camera.DOWNWARD_CAM_MAT_BASE),
        policy_onnx="policy.onnx",
        policy_fp16_onnx="policy_fp16.onnx",
        unet_onnx="unet.onnx",
        unet_fp16_onnx="unet_fp16.onnx",
        policy_input_names=POLICY_INPUT_NAMES,
        policy_output_names=POLICY_OUTPUT_NAMES,
        unet_input_names=UNET_INPUT_NAMES,
        unet_output_names=UNET_OUTPUT_NAMES,
        onnx_opset=ONNX_OPSET,
        fp16_tolerance_abs=float(fp16_tolerance_abs),
        source_policy=source_policy,
        source_unet=source_unet,
    )


def _max_abs(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))


def export_bundle(
    out_dir: str | os.PathLike,
    cfg,
    policy_fn: Callable[[jax.Array, jax.Array, jax.Array], jax.Array],
    unet_fn: Callable[[jax.Array, jax.Array], jax.Array],
    policy_inputs: Mapping[str, np.ndarray],
    unet_inputs: Mapping[str, np.ndarray],
) -> dict:
    """Export both networks (fp32 + fp16), check parity on recorded inputs, write build_trt.sh, checksums and
    deploy.json into ``out_dir``. Returns the parity metrics.

    policy_fn(o_his (1, H*106), height (1, 425), o_pro (1, 106)) -> action (1, 32): *raw* observations in,
    i.e. normalization already wrapped (see :func:`normalized`).
    unet_fn(raw_height_m (1, 25, 17), mask (1, 25, 17) float) -> height_m (1, 25, 17): the height head only.
    policy_inputs / unet_inputs: recorded batches (N, ...) keyed by the input names; every row is checked.
    Raises ValueError if the fp32 parity exceeds FP32_PARITY_TOLERANCE_ABS + _REL x max |output| or fp16
    exceeds cfg.fp16_tolerance_abs.
    """
    import json

    from gaphl.deploy import bundle as B

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    meta_common = {
        "gaphl.deploy_config": json.dumps(cfg.to_json_dict()),
        "gaphl.observation_normalization": "in_graph",
        "gaphl.opset": str(ONNX_OPSET),
    }
    d_his = cfg.history_length * cfg.o_pro_dim
    n_cells = int(np.prod(cfg.heightmap_shape))
    shapes_pol = dict(zip(POLICY_INPUT_NAMES, [(1, d_his), (1, n_cells), (1, cfg.o_pro_dim)], strict=True))
    shapes_unet = {n: (1, *cfg.heightmap_shape) for n in UNET_INPUT_NAMES}
    pol = export_function(policy_fn, shapes_pol, POLICY_OUTPUT_NAMES, "gaphl_policy",
                          meta_common | {
                              "gaphl.role": "student_policy",
                              "gaphl.inputs": json.dumps({k: list(v) for k, v in shapes_pol.items()}),
                              "gaphl.outputs": json.dumps({"action": [1, len(cfg.joint_names) + 1]})})
    unet = export_function(unet_fn, shapes_unet, UNET_OUTPUT_NAMES, "gaphl_unet_height",
                           meta_common | {
                               "gaphl.role": "unet_height_head",
                               "gaphl.inputs": json.dumps({k: list(v) for k, v in shapes_unet.items()}),
                               "gaphl.outputs": json.dumps({"height_m": [1, *cfg.heightmap_shape]})})
    pol16, unet16 = convert_float16(pol), convert_float16(unet)

    metrics: dict = {}
    for name, fn, m32, m16, inputs in (("policy", policy_fn, pol, pol16, policy_inputs),
                                       ("unet", unet_fn, unet, unet16, unet_inputs)):
        names = list(inputs)
        n = len(next(iter(inputs.values())))
        err32 = err16 = scale = 0.0
        for i in range(n):
            row = {k: np.asarray(inputs[k][i:i + 1], np.float32) for k in names}
            ref = np.asarray(jax.jit(fn)(*[row[k] for k in names]))
            (y32,) = run_onnx(m32, row)
            (y16,) = run_onnx(m16, row)
            err32, err16 = max(err32, _max_abs(y32, ref)), max(err16, _max_abs(y16, y32))
            scale = max(scale, float(np.max(np.abs(ref))))
        tol32 = FP32_PARITY_TOLERANCE_ABS + FP32_PARITY_TOLERANCE_REL * scale
        metrics[f"{name}_fp32_max_abs_err"] = err32
        metrics[f"{name}_fp32_tolerance"] = tol32
        metrics[f"{name}_fp16_max_abs_err"] = err16
        metrics[f"{name}_parity_rows"] = n
        if err32 > tol32:
            raise ValueError(f"{name}.onnx fp32 differs from JAX by {err32:.3g} > {tol32:.3g} "
                             f"({FP32_PARITY_TOLERANCE_ABS} + {FP32_PARITY_TOLERANCE_REL} x max |output| "
                             f"{scale:.3g})")
        if err16 > cfg.fp16_tolerance_abs:
            raise ValueError(f"{name}_fp16.onnx differs from fp32 by {err16:.3g} > {cfg.fp16_tolerance_abs}")
    for m in (pol16, unet16):
        set_metadata(m, get_metadata(m) | {"gaphl.precision": "fp16 weights/activations, fp32 I/O"})
    save_model(pol, out / cfg.policy_onnx)
    save_model(pol16, out / cfg.policy_fp16_onnx)
    save_model(unet, out / cfg.unet_onnx)
    save_model(unet16, out / cfg.unet_fp16_onnx)
    script = out / "build_trt.sh"
    write_text_atomic(script,
                      build_trt_script(cfg.onnx_files, fp16_from_fp32=(cfg.policy_onnx, cfg.unet_onnx)))
    script.chmod(0o755)
    B.write_deploy_json(out, cfg, extra_files=("build_trt.sh",))
    B.write_checksums_file(out, cfg.onnx_files + ("build_trt.sh", B.DEPLOY_JSON))
    return metrics


# ---------------------------------------------------------------------------------------------------------
# The real networks -> exportable functions
# ---------------------------------------------------------------------------------------------------------
# Policy ONNX input name -> the env observation key it carries (architecture.md).
POLICY_INPUT_OBS_KEYS = {"o_his": "o_his", "height": "height_noisy", "o_pro": "o_pro_noisy"}


def student_policy_fn(net_cfg, params: Mapping, obs_mean: Mapping[str, np.ndarray] | None,
                      obs_std: Mapping[str, np.ndarray] | None, obs_clip: float | None
                      ) -> Callable[[jax.Array, jax.Array, jax.Array], jax.Array]:
    """The deployable student ``(o_his, height, o_pro)`` (raw, batch-first) -> action mean (B, 32).

    ``obs_mean`` / ``obs_std`` are keyed by env observation keys (``o_his``, ``height_noisy``,
    ``o_pro_noisy``; others ignored), as in the training normalizer; None = no normalization.
    """
    from gaphl.rl import networks

    def raw_fn(o_his, height, o_pro):
        obs = {"o_his": o_his, "height_noisy": height, "o_pro_noisy": o_pro}
        return networks.student_mean(net_cfg, params, obs)

    mean = {k: obs_mean[v] for k, v in POLICY_INPUT_OBS_KEYS.items()} if obs_mean is not None else None
    std = {k: obs_std[v] for k, v in POLICY_INPUT_OBS_KEYS.items()} if obs_std is not None else None
    return normalized(raw_fn, POLICY_INPUT_NAMES, mean, std, obs_clip)


def unet_height_fn(apply_fn, params) -> Callable[[jax.Array, jax.Array], jax.Array]:
    """The U-Net height head only ``(raw_height_m (B,25,17), mask (B,25,17) float) -> height_m (B,25,17)``."""
    return lambda raw, mask: apply_fn(params, raw, mask)[0]


def onnx_latency_ms(apply_fn, params, config, repeats: int = 300) -> dict[str, float | str]:
    """Single-frame (batch 1) latency of the exported height head on onnxruntime's CPU
    provider, milliseconds."""
    import time

    import onnxruntime as ort

    from gaphl.sim import grid

    shapes = {n: (1, *grid.HEIGHTMAP_SHAPE) for n in UNET_INPUT_NAMES}
    model = export_function(lambda r, m: apply_fn(params, r, m)[0], shapes, ("height_m",), "unet_latency")
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    sess = ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])
    feed = {UNET_INPUT_NAMES[0]: np.full((1, *grid.HEIGHTMAP_SHAPE), -0.9, np.float32),
            UNET_INPUT_NAMES[1]: np.ones((1, *grid.HEIGHTMAP_SHAPE), np.float32)}
    for _ in range(20):
        sess.run(None, feed)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        sess.run(None, feed)
        times.append(1e3 * (time.perf_counter() - t))
    return {"median_ms": float(np.median(times)), "p99_ms": float(np.percentile(times, 99)),
            "device": "onnxruntime CPUExecutionProvider, 1 thread", "features": list(config.features)}
