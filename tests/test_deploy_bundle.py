"""deploy.json round trip and validation: missing files, wrong checksums, unknown/missing keys are refused."""

import dataclasses
import hashlib
import json

import pytest

from gaphl.deploy import bundle as B
from gaphl.deploy.export import default_deploy_config


@pytest.fixture()
def cfg():
    return default_deploy_config(history_length=5, action_scale_rad=0.25, source_policy="p", source_unet="u")


@pytest.fixture()
def bundle_dir(tmp_path, cfg):
    for i, rel in enumerate(cfg.onnx_files + ("build_trt.sh",)):
        (tmp_path / rel).write_bytes(f"file {i}".encode())
    B.write_deploy_json(tmp_path, cfg, extra_files=("build_trt.sh",))
    return tmp_path


def test_round_trip_equals(bundle_dir, cfg):
    assert B.load_bundle(bundle_dir) == cfg


def test_checksums_are_sha256_of_file_bytes(bundle_dir, cfg):
    doc = json.loads((bundle_dir / "deploy.json").read_text())
    assert doc["files"]["policy.onnx"] == hashlib.sha256(b"file 0").hexdigest()
    assert set(doc["files"]) == set(cfg.onnx_files) | {"build_trt.sh"}


def test_default_config_values(cfg):
    assert len(cfg.joint_names) == 31 and cfg.joint_names[3] == "left_knee"
    assert cfg.o_pro_dim == 106 and cfg.ctrl_dt_s == pytest.approx(0.02)
    assert cfg.action_scale_rad == (0.25,) * 31
    assert cfg.camera_rot_in_base == (1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0)


def test_missing_file_is_refused_by_name(bundle_dir):
    (bundle_dir / "unet_fp16.onnx").unlink()
    with pytest.raises(B.BundleError, match=r"bundle file missing: .*unet_fp16\.onnx"):
        B.load_bundle(bundle_dir)


def test_wrong_checksum_is_refused_by_name(bundle_dir):
    (bundle_dir / "policy.onnx").write_bytes(b"tampered")
    with pytest.raises(B.BundleError, match=r"checksum mismatch for .*policy\.onnx"):
        B.load_bundle(bundle_dir)
    B.load_bundle(bundle_dir, verify_checksums=False)  # still loadable on purpose


def test_missing_deploy_json_and_corrupt_json(tmp_path, bundle_dir):
    with pytest.raises(B.BundleError, match="deploy.json not found"):
        B.load_bundle(tmp_path / "nowhere")
    (bundle_dir / "deploy.json").write_text("{not json")
    with pytest.raises(B.BundleError, match="not valid JSON"):
        B.load_bundle(bundle_dir)


def test_unknown_and_missing_keys_are_refused(bundle_dir):
    path = bundle_dir / "deploy.json"
    doc = json.loads(path.read_text())
    path.write_text(json.dumps(doc | {"typo_key": 1}))
    with pytest.raises(B.BundleError, match="unknown keys.*typo_key"):
        B.load_bundle(bundle_dir)
    del doc["kp_nm_per_rad"]
    path.write_text(json.dumps(doc))
    with pytest.raises(B.BundleError, match="missing keys.*kp_nm_per_rad"):
        B.load_bundle(bundle_dir)


def test_inconsistent_values_are_refused(cfg):
    with pytest.raises(B.BundleError, match="kp_nm_per_rad has 30 entries"):
        dataclasses.replace(cfg, kp_nm_per_rad=cfg.kp_nm_per_rad[:30])
    with pytest.raises(B.BundleError, match="NaN"):
        dataclasses.replace(cfg, ctrl_dt_s=float("nan"))


def test_checksums_file_is_sha256sum_format(bundle_dir):
    out = B.write_checksums_file(bundle_dir, ("policy.onnx",))
    assert out.read_text() == f"{hashlib.sha256(b'file 0').hexdigest()}  policy.onnx\n"


def test_deploy_json_describes_every_tensor_and_the_action_layout(bundle_dir, cfg):
    tensors = json.loads((bundle_dir / "deploy.json").read_text())["tensors"]
    assert set(tensors) == set(cfg.onnx_files)
    policy = tensors[cfg.policy_onnx]
    assert policy["inputs"]["o_his"]["shape"] == [1, 5 * 106]  # history_length 5 x o_pro 106
    assert policy["inputs"]["height"]["shape"] == [1, 25 * 17]
    assert policy["outputs"]["action"]["shape"] == [1, 32]
    assert set(policy["outputs"]["action"]["layout"]) == {"[0:31]", "[31]"}
    assert "gait frequency" in policy["outputs"]["action"]["layout"]["[31]"]
    assert tensors[cfg.unet_onnx]["inputs"]["mask"]["shape"] == [1, 25, 17]
    assert all(t["dtype"] == "float32" for net in tensors.values() for io in ("inputs", "outputs")
               for t in net[io].values())
