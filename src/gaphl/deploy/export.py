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
import tempfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import onnx
from jax2onnx import to_onnx
from onnx import TensorProto, helper, numpy_helper

ONNX_OPSET = 17
"""Newest opset parsed by both TensorRT 8.6 and TensorRT 10 (JetPack 6.x)."""
NORM_STD_FLOOR = 1e-2
"""Lower bound on the normalizer std baked into the graph (keeps fp16 activations finite)."""


def _atomic_save(model: onnx.ModelProto, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    onnx.save_model(model, tmp)
    os.replace(tmp, path)
    return path


def set_metadata(model: onnx.ModelProto, metadata: Mapping[str, str]) -> onnx.ModelProto:
    """Replace the model's ``metadata_props`` by ``metadata`` (str -> str), in place; returns the model."""
    del model.metadata_props[:]
    for k, v in metadata.items():
        if not isinstance(v, str):
            raise TypeError(f"ONNX metadata value for {k!r} must be a str (json.dumps it), got {type(v).__name__}")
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
    """Trace a JAX function of float32 arrays (positional, in ``input_shapes`` order) into a checked ONNX model.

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
) -> Callable[..., jax.Array]:
    """Wrap ``fn(*normalized_inputs)`` so it takes raw inputs: ``x_i -> (x_i - mean_i) * (1 / max(std_i, floor))``.

    Inputs without an entry in ``obs_mean`` pass through unchanged. Means/stds are (D,) per input name.
    """
    obs_mean, obs_std = dict(obs_mean or {}), dict(obs_std or {})
    consts = {}
    for name in input_names:
        if name in obs_mean:
            mean = np.asarray(obs_mean[name], np.float32)
            inv = 1.0 / np.maximum(np.asarray(obs_std[name], np.float32), NORM_STD_FLOOR)
            if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(inv))):
                raise ValueError(f"normalizer for {name!r} contains NaN/inf; the policy checkpoint is corrupt")
            consts[name] = (mean, inv)

    def wrapped(*xs: jax.Array) -> jax.Array:
        ys = [(x - consts[n][0]) * consts[n][1] if n in consts else x for n, x in zip(input_names, xs, strict=True)]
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
                    attr.t.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(attr.t).astype(np.float16), attr.t.name))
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
            head.append(helper.make_node("Cast", [inp.name], [rename[inp.name]], to=TensorProto.FLOAT16, name=f"cast_in_{inp.name}"))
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
            tail.append(helper.make_node("Cast", [src], [out.name], to=TensorProto.FLOAT, name=f"cast_out_{out.name}"))
    nodes = head + list(g.node) + tail
    del g.node[:]
    g.node.extend(nodes)
    del g.value_info[:]
    m = onnx.shape_inference.infer_shapes(m, strict_mode=True)
    onnx.checker.check_model(m, full_check=True)
    return m


def save_model(model: onnx.ModelProto, path: str | os.PathLike) -> Path:
    """Save to ``path`` via a temp file + rename (a single self-contained .onnx; our nets are < 2 GB)."""
    return _atomic_save(model, Path(path))


def op_types(model: onnx.ModelProto) -> set[str]:
    """The set of op types in the top-level graph."""
    return {n.op_type for n in model.graph.node}


def run_onnx(model: onnx.ModelProto | str | os.PathLike, inputs: Mapping[str, np.ndarray]) -> list[np.ndarray]:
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
        "# Build TensorRT engines on the Jetson Orin (JetPack 6: TensorRT 8.6 or 10.x). Run inside the bundle folder.",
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
