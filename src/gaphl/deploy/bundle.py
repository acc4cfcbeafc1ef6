"""The deploy bundle: ``deploy.json`` (schema = :class:`DeployConfig`), sha256 checksums, validation. No JAX.

A bundle is a folder::

    deploy/
      deploy.json          DeployConfig fields + "files": {relative path: sha256 hex}
      policy.onnx          student policy, fp32, batch 1, normalization baked in
      policy_fp16.onnx     the same with fp16 weights/activations, fp32 I/O
      unet.onnx            U-Net height head (edge head dropped), fp32, batch 1
      unet_fp16.onnx
      build_trt.sh         trtexec commands for the Jetson (TensorRT 8.6 / 10, JetPack 6)

``load_bundle`` refuses a bundle whose deploy.json is missing/corrupt/has unknown or missing keys, whose
listed files are missing, or whose checksums do not match, with a :class:`BundleError` that names the file
and says how to fix it.

deploy.json is flat (one key per setting, units in the names) so that a C++ runtime on the robot reads it
with one lookup per value.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping
from pathlib import Path

from gaphl.core.fileio import sha256_file, write_text_atomic

SCHEMA_VERSION = 1
DEPLOY_JSON = "deploy.json"

# The o_pro segments (names, sizes, order) are the env's layout, gaphl.sim.observations.O_PRO_LAYOUT: the
# exporter writes them into deploy.json (o_pro_segment_*), and the runtime assembles o_pro from there.


class BundleError(ValueError):
    """A deploy bundle (or deploy.json) that cannot be used; the message names the file and the fix."""


@dataclasses.dataclass(frozen=True)
class DeployConfig:
    """Everything the robot-side runtime needs besides the ONNX graphs. Serialized flat as deploy.json."""

    # robot
    joint_names: tuple[str, ...]
    """Actuated joints in policy order (31)."""
    default_pose_rad: tuple[float, ...]
    """Joint offsets of the action and the observation (31,)."""
    kp_nm_per_rad: tuple[float, ...]
    """PD stiffness per joint (31,)."""
    kd_nm_s_per_rad: tuple[float, ...]
    """PD damping per joint (31,)."""
    torque_limit_nm: tuple[float, ...]
    """Symmetric torque clip per joint (31,)."""
    action_scale_rad: tuple[float, ...]
    """q_target = default_pose + action_scale * action[:31] (31,)."""
    # timing
    ctrl_dt_s: float
    """Policy / U-Net period (0.02 s = 50 Hz)."""
    pd_dt_s: float
    """PD loop period (0.001 s = 1 kHz on the robot; the physics step in sim)."""
    # gait (gaphl.sim.gait.GaitConfig)
    gait_nominal_frequency_hz: float
    gait_frequency_scale_hz: float
    gait_frequency_min_hz: float
    gait_frequency_max_hz: float
    gait_filter_window: int
    gait_action_enabled: bool
    """False for the ``sts_nogait`` ablation: the clock runs at the nominal frequency,
    action[31] is ignored."""
    gait_clock_observed: bool
    """False for ``sts_nogait``: the gait segment of o_pro is zeros (env ``gait_clock_enabled``)."""
    # observation
    history_length: int
    """Number of o_pro_noisy frames in o_his, oldest first."""
    o_pro_segment_names: tuple[str, ...]
    o_pro_segment_sizes: tuple[int, ...]
    o_pro_segment_scales: tuple[float, ...]
    """Multiplier applied to each raw o_pro segment before it enters the policy (and the history)."""
    observation_normalization: str
    """Where the running mean/std normalization happens: "in_graph" (baked into policy.onnx)."""
    # height map (gaphl.sim.grid)
    heightmap_shape: tuple[int, int]
    heightmap_cell_size_m: float
    # camera (gaphl.perception.camera)
    camera_width_px: int
    camera_height_px: int
    camera_fx_px: float
    camera_fy_px: float
    camera_cx_px: float
    camera_cy_px: float
    camera_min_depth_m: float
    camera_max_depth_m: float
    camera_pos_in_base_m: tuple[float, float, float]
    """Camera optical centre in the base (pelvis) frame."""
    camera_rot_in_base: tuple[float, ...]
    """Row-major 3x3 ``cam_mat_base`` of gaphl.perception.camera: its columns are the OpenCV camera axes (x
    along image columns, y along rows, z optical) in the base frame, i.e. the rotation camera -> base."""
    # networks (file names relative to the bundle)
    policy_onnx: str
    policy_fp16_onnx: str
    unet_onnx: str
    unet_fp16_onnx: str
    policy_input_names: tuple[str, ...]
    policy_output_names: tuple[str, ...]
    unet_input_names: tuple[str, ...]
    unet_output_names: tuple[str, ...]
    onnx_opset: int
    fp16_tolerance_abs: float
    """Documented max |fp16 - fp32| of the action on the recorded parity inputs."""
    # provenance
    source_policy: str
    source_unet: str
    camera_carve_below_camera_m: float = 0.0
    """Pit carving of the raw map (``CameraIntrinsics.carve_below_camera_m`` = nominal camera height +
    ``CameraConfig.pit_carve_depth_m`` of the camera the U-Net was trained with): a hole that a ray crossed
    this far below the camera reads as a pit; 0 = off (bundles written before the field load as off)."""
    schema_version: int = SCHEMA_VERSION

    def __post_init__(self) -> None:
        n = len(self.joint_names)
        for name in ("default_pose_rad", "kp_nm_per_rad", "kd_nm_s_per_rad", "torque_limit_nm",
                     "action_scale_rad"):
            if len(getattr(self, name)) != n:
                raise BundleError(f"deploy.json: {name} has {len(getattr(self, name))} entries, expected {n} "
                                  "(one per joint)")
        segs = (self.o_pro_segment_names, self.o_pro_segment_sizes, self.o_pro_segment_scales)
        if len({len(s) for s in segs}) != 1:
            raise BundleError("deploy.json: o_pro_segment_names/sizes/scales must have the same length")
        if len(self.camera_rot_in_base) != 9 or len(self.camera_pos_in_base_m) != 3:
            raise BundleError("deploy.json: camera_rot_in_base needs 9 values (row-major 3x3), "
                              "camera_pos_in_base_m 3")
        if self.observation_normalization != "in_graph":
            raise BundleError(f"deploy.json: observation_normalization={self.observation_normalization!r}, "
                              "only 'in_graph' is supported")
        if not self.gait_frequency_min_hz <= self.gait_nominal_frequency_hz <= self.gait_frequency_max_hz:
            raise BundleError("deploy.json: gait nominal frequency outside [min, max]")
        if self.gait_filter_window < 1 or self.history_length < 1:
            raise BundleError("deploy.json: gait_filter_window and history_length must be >= 1")
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            vals = v if isinstance(v, tuple) else (v,)
            if any(isinstance(x, float) and not math.isfinite(x) for x in vals):
                raise BundleError(f"deploy.json: {f.name} contains NaN/inf")

    @property
    def o_pro_dim(self) -> int:
        return int(sum(self.o_pro_segment_sizes))

    @property
    def onnx_files(self) -> tuple[str, ...]:
        return (self.policy_onnx, self.policy_fp16_onnx, self.unet_onnx, self.unet_fp16_onnx)

    def to_json_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_json_dict(cls, d: Mapping, source: str = DEPLOY_JSON) -> DeployConfig:
        """Strict: unknown or missing keys raise BundleError naming ``source``."""
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - set(fields))
        if unknown:
            raise BundleError(f"{source}: unknown keys {unknown}; the bundle was written by a different "
                              "gaphl version, re-run stage 05")
        missing = sorted(n for n, f in fields.items() if n not in d and f.default is dataclasses.MISSING)
        if missing:
            raise BundleError(f"{source}: missing keys {missing}; re-run stage 05 to rewrite the bundle")
        if d.get("schema_version", SCHEMA_VERSION) != SCHEMA_VERSION:
            raise BundleError(f"{source}: schema_version {d['schema_version']} != {SCHEMA_VERSION}; "
                              "re-export the bundle")
        kw = {k: tuple(tuple(x) if isinstance(x, list) else x for x in v) if isinstance(v, list) else v
              for k, v in d.items()}
        return cls(**kw)


def describe_tensors(cfg: DeployConfig) -> dict:
    """Name, shape, dtype and meaning of every ONNX input and output of the bundle (``deploy.json``'s
    ``tensors``, derived from the config: never read back). The action layout: 31 joint-target offsets + 1
    gait-frequency entry."""
    n = len(cfg.joint_names)
    segments = ", ".join(f"{name} [{size}]"
                         for name, size in zip(cfg.o_pro_segment_names, cfg.o_pro_segment_sizes,
                                                                   strict=True))
    hm = f"{cfg.heightmap_shape[0]} x {cfg.heightmap_shape[1]}"
    tensors = {
        cfg.policy_onnx: {
            "inputs": {
                "o_his": {"shape": [1, cfg.history_length * cfg.o_pro_dim], "dtype": "float32",
                          "meaning": f"the last {cfg.history_length} o_pro frames, oldest first, raw "
                                     "(normalized inside the graph)"},
                "height": {"shape": [1, math.prod(cfg.heightmap_shape)], "dtype": "float32",
                           "meaning": f"height map terrain_z - base_z (m), {hm} cells of "
                                      f"{cfg.heightmap_cell_size_m} m row-major (ix forward, iy to the "
                                      "left): the U-Net's height_m, flattened"},
                "o_pro": {"shape": [1, cfg.o_pro_dim], "dtype": "float32",
                          "meaning": f"proprioception, segments in order: {segments}; each segment times "
                                     "o_pro_segment_scales (deploy.json)"}},
            "outputs": {"action": {"shape": [1, n + 1], "dtype": "float32", "layout": {
                f"[0:{n}]": f"joint-target offsets in joint_names order: q_target_rad = default_pose_rad + "
                            f"action_scale_rad * action[0:{n}] (PD with kp/kd of deploy.json)",
                f"[{n}]": "gait frequency: f_hz = gait_nominal_frequency_hz + gait_frequency_scale_hz * "
                          "action[31], clipped to [gait_frequency_min_hz, gait_frequency_max_hz], "
                          "moving average over gait_filter_window ticks (ignored when "
                          "gait_action_enabled is false)"}}}},
        cfg.unet_onnx: {
            "inputs": {"raw_height_m": {"shape": [1, *cfg.heightmap_shape], "dtype": "float32",
                                        "meaning": "raw height map from the depth image, terrain_z - "
                                                   "base_z (m); holes: any value (0)"},
                       "mask": {"shape": [1, *cfg.heightmap_shape], "dtype": "float32",
                                "meaning": "1 where raw_height_m is valid, 0 in holes"}},
            "outputs": {"height_m": {"shape": [1, *cfg.heightmap_shape], "dtype": "float32",
                                     "meaning": "reconstructed height map (m); flatten "
                                                "row-major into height"}}},
    }
    tensors[cfg.policy_fp16_onnx] = {**tensors[cfg.policy_onnx], "precision": "fp16 inside, fp32 I/O"}
    tensors[cfg.unet_fp16_onnx] = {**tensors[cfg.unet_onnx], "precision": "fp16 inside, fp32 I/O"}
    return tensors


def write_deploy_json(bundle_dir: str | os.PathLike, cfg: DeployConfig,
                      extra_files: tuple[str, ...] = ()) -> Path:
    """Write ``deploy.json`` with sha256 of every ONNX file and ``extra_files`` (relative to ``bundle_dir``).

    All referenced files must already exist in ``bundle_dir``. Written to a temp file and renamed.
    """
    root = Path(bundle_dir)
    files = {}
    for rel in cfg.onnx_files + tuple(extra_files):
        p = root / rel
        if not p.is_file():
            raise BundleError(f"write_deploy_json: {p} does not exist; export it before writing deploy.json")
        files[rel] = sha256_file(p)
    doc = cfg.to_json_dict() | {"tensors": describe_tensors(cfg), "files": files}
    out = root / DEPLOY_JSON
    write_text_atomic(out, json.dumps(doc, indent=2) + "\n")
    return out


def load_bundle(bundle_dir: str | os.PathLike, verify_checksums: bool = True) -> DeployConfig:
    """Read and validate a bundle. Raises BundleError naming the offending file and the fix."""
    root = Path(bundle_dir)
    path = root / DEPLOY_JSON
    if not path.is_file():
        raise BundleError(f"{path} not found: not a deploy bundle (run stage 05_export_deploy to create one)")
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise BundleError(f"{path} is not valid JSON ({e}); re-run stage 05 to rewrite it") from e
    if not isinstance(doc, dict) or not isinstance(doc.get("files"), dict):
        raise BundleError(f"{path}: expected an object with a 'files' map of sha256 checksums; "
                          "re-run stage 05")
    files = doc.pop("files")
    doc.pop("tensors", None)  # derived from the config (describe_tensors); bundles before it have none
    cfg = DeployConfig.from_json_dict(doc, source=str(path))
    for rel in cfg.onnx_files:
        if rel not in files:
            raise BundleError(f"{path}: no checksum for {rel}; re-run stage 05 to rewrite deploy.json")
    for rel, digest in files.items():
        p = root / rel
        if not p.is_file():
            raise BundleError(f"bundle file missing: {p} (listed in {path}); copy the complete bundle folder "
                              "or re-run stage 05")
        if verify_checksums:
            got = sha256_file(p)
            if got != digest:
                raise BundleError(
                    f"checksum mismatch for {p}: deploy.json says {digest[:12]}..., file is {got[:12]}...; "
                    "the file is corrupt or from another export, copy the bundle again or re-run stage 05"
                )
    return cfg


CHECKSUMS_FILE = "checksums.sha256"


def write_checksums_file(bundle_dir: str | os.PathLike, rel_paths: tuple[str, ...]) -> Path:
    """Write ``checksums.sha256`` in ``sha256sum -c`` format for ``rel_paths`` (what
    build_trt.sh checks first)."""
    root = Path(bundle_dir)
    text = "".join(f"{sha256_file(root / rel)}  {rel}\n" for rel in rel_paths)
    out = root / CHECKSUMS_FILE
    write_text_atomic(out, text)
    return out
