"""ONNX export: opset/batch/metadata, normalization baked in, fp32 parity 1e-5, fp16 within tolerance."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import onnx
import pytest

from gaphl.deploy import export
from gaphl.perception import unet


class _MLP(nn.Module):
    @nn.compact
    def __call__(self, a, b):
        x = jnp.concatenate([a, b], axis=-1)
        x = nn.elu(nn.Dense(64)(x))
        return nn.Dense(32)(x)


class _ConvNet(nn.Module):
    """A tiny U-Net-like graph: conv, max-pool, nearest upsample, skip concat, 1x1 head."""

    @nn.compact
    def __call__(self, x):
        h = nn.elu(nn.Conv(8, (3, 3))(x))
        d = nn.max_pool(h, window_shape=(2, 2), strides=(2, 2), padding="SAME")
        d = nn.elu(nn.Conv(16, (3, 3))(d))
        u = jax.image.resize(d, (d.shape[0], 26, 18, 16), "nearest")[:, :25, :17]
        return nn.Conv(1, (1, 1))(jnp.concatenate([u, h], axis=-1))[..., 0]


@pytest.fixture(scope="module")
def mlp_export():
    net = _MLP()
    params = net.init(jax.random.key(0), jnp.zeros((1, 10)), jnp.zeros((1, 6)))
    mean = {"a": np.linspace(-1, 1, 10).astype(np.float32), "b": np.full(6, 3.0, np.float32)}
    std = {"a": np.full(10, 2.0, np.float32), "b": np.array([1e-4, 1, 1, 1, 1, 4], np.float32)}
    raw_fn = lambda a, b: net.apply(params, a, b)
    fn = export.normalized(raw_fn, ("a", "b"), mean, std)
    model = export.export_function(fn, {"a": (1, 10), "b": (1, 6)}, ["action"], "mlp", {"k": "v"})
    return raw_fn, fn, model, mean, std


def test_export_is_opset17_batch1_with_metadata(mlp_export):
    _, _, model, _, _ = mlp_export
    assert [o.version for o in model.opset_import if o.domain in ("", "ai.onnx")] == [export.ONNX_OPSET]
    dims = [[d.dim_value for d in i.type.tensor_type.shape.dim] for i in model.graph.input]
    assert dims == [[1, 10], [1, 6]]
    assert [o.name for o in model.graph.output] == ["action"]
    assert export.get_metadata(model) == {"k": "v"}


def test_normalization_baked_into_graph_matches_manual(mlp_export):
    raw_fn, _, model, mean, std = mlp_export
    rng = np.random.default_rng(0)
    a = rng.normal(size=(1, 10)).astype(np.float32)
    b = (mean["b"] + 0.01 * rng.normal(size=(1, 6))).astype(np.float32)
    # std 1e-4 is floored to 1e-2: (b - 3) / 1e-2 for the first entry.
    b_norm = (b - mean["b"]) / np.maximum(std["b"], 1e-2)
    expected = np.asarray(raw_fn((a - mean["a"]) / 2.0, b_norm))
    (got,) = export.run_onnx(model, {"a": a, "b": b})
    np.testing.assert_allclose(got, expected, atol=1e-5, rtol=0)


def test_fp16_variant_keeps_fp32_io_and_is_close(mlp_export):
    _, fn, model, _, _ = mlp_export
    m16 = export.convert_float16(model)
    assert all(i.type.tensor_type.elem_type == onnx.TensorProto.FLOAT for i in m16.graph.input)
    assert all(o.type.tensor_type.elem_type == onnx.TensorProto.FLOAT for o in m16.graph.output)
    assert all(t.data_type != onnx.TensorProto.FLOAT for t in m16.graph.initializer)
    rng = np.random.default_rng(1)
    a = rng.normal(size=(1, 10)).astype(np.float32)
    b = (3.0 + 0.01 * rng.normal(size=(1, 6))).astype(np.float32)
    (y32,) = export.run_onnx(model, {"a": a, "b": b})
    (y16,) = export.run_onnx(m16, {"a": a, "b": b})
    assert not np.array_equal(y16, y32)  # really computed in fp16
    np.testing.assert_allclose(y16, y32, atol=2e-2, rtol=0)


def test_conv_net_export_parity_and_trt_ops():
    net = _ConvNet()
    params = net.init(jax.random.key(1), jnp.zeros((1, 25, 17, 1)))
    fn = lambda x: net.apply(params, x)
    model = export.export_function(fn, {"x": (1, 25, 17, 1)}, ["height"], "conv")
    assert export.op_types(model) <= {"Conv", "Elu", "MaxPool", "Resize", "Slice", "Concat", "Transpose",
                                      "Squeeze",
                                      "Reshape", "Gather", "Identity"}
    x = np.random.default_rng(2).normal(size=(1, 25, 17, 1)).astype(np.float32)
    (y,) = export.run_onnx(model, {"x": x})
    np.testing.assert_allclose(y, np.asarray(fn(x)), atol=1e-5, rtol=0)
    m16 = export.convert_float16(model)
    (y16,) = export.run_onnx(m16, {"x": x})
    assert y16.shape == (1, 25, 17)
    np.testing.assert_allclose(y16, y, atol=2e-2, rtol=0)


def test_nan_normalizer_is_refused():
    with pytest.raises(ValueError, match="NaN"):
        export.normalized(lambda a: a, ("a",), {"a": np.array([np.nan])}, {"a": np.array([1.0])})


def test_build_trt_script_has_one_trtexec_per_engine():
    s = export.build_trt_script(["policy.onnx", "unet.onnx"], fp16_from_fp32=["policy.onnx"])
    assert s.startswith("#!/usr/bin/env bash")
    assert s.count("--onnx=") == 3
    assert "--onnx=policy.onnx --saveEngine=policy_trtfp16.engine --fp16" in s
    assert "sha256sum -c checksums.sha256" in s


def test_level_channel_unet_exports_with_the_same_two_inputs():
    """The level channel is built inside the graph: raw map + mask in, onnxruntime = jax (1e-5 m)."""
    config = unet.UNetConfig(features=(8, 16), level_channel=True)
    params = unet.init_params(config, jax.random.PRNGKey(3))
    fn = export.unet_height_fn(unet.make_apply_fn(config), params)
    names = export.UNET_INPUT_NAMES  # (raw height, mask)
    model = export.export_function(fn, {n: (1, 25, 17) for n in names}, ["height_m"], "unet_level")
    rng = np.random.default_rng(4)
    raw = (-0.8 + 0.05 * rng.normal(size=(1, 25, 17))).astype(np.float32)
    mask = (rng.uniform(size=(1, 25, 17)) > 0.3).astype(np.float32)
    (y,) = export.run_onnx(model, dict(zip(names, (raw, mask), strict=True)))
    np.testing.assert_allclose(y, np.asarray(fn(raw, mask)), atol=1e-5, rtol=0)
