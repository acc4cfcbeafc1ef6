"""The numpy runtime: pure pieces against hand values / gaphl.sim.gait, a tick on a real exported bundle, a
short sim-to-sim episode, and the observation assembly against GaphlEnv for the same state."""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from gaphl.deploy import export, native_loop, runtime, sim2sim
from gaphl.perception import camera, unet
from gaphl.rl import networks
from gaphl.sim import gait
from gaphl.sim.robot import constants as rc

H = 3


@pytest.fixture(scope="module")
def cfg():
    return export.default_deploy_config(history_length=H, action_scale_rad=0.25)


def test_projected_gravity_hand_values():
    np.testing.assert_allclose(runtime.projected_gravity(np.array([1.0, 0, 0, 0])), [0, 0, -1], atol=1e-7)
    # 90 deg roll about x: world -z seen in the base frame is -y... R^T(-e_z) with R = Rx(90): (0, -1, 0)
    q = np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0])
    np.testing.assert_allclose(runtime.projected_gravity(q), [0, -1, 0], atol=1e-6)
    # 90 deg pitch about y: (1, 0, 0)
    q = np.array([np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0])
    np.testing.assert_allclose(runtime.projected_gravity(q), [1, 0, 0], atol=1e-6)


def test_gait_post_processing_equals_gaphl_gait(cfg):
    g = gait.GaitConfig()
    buf_np = runtime.initial_state(cfg).gait_buffer_hz
    buf_j, phase_np, phase_j = gait.init_filter(g.filter_window,
                                                g.nominal_frequency_hz), 0.0, jnp.float32(0.0)
    for a in (0.5, 3.0, -3.0, 0.1, -0.2, 1.0):  # includes clipped values on both sides
        phase_np, f_np, buf_np = runtime.post_process_gait(cfg, a, buf_np, phase_np)
        phase_j, f_j, buf_j, _ = gait.process_gait_action(jnp.float32(a), buf_j, phase_j, cfg.ctrl_dt_s, g)
        assert phase_np == pytest.approx(float(phase_j),
                                         abs=1e-6) and f_np == pytest.approx(float(f_j), abs=1e-6)
    # hand value for the first step: f_raw = 1.15, buffer [1, 1, 1, 1.15] -> 1.0375 Hz, phase 0.02075
    p, f, b = runtime.post_process_gait(cfg, 0.5, runtime.initial_state(cfg).gait_buffer_hz, 0.0)
    assert f == pytest.approx(1.0375) and p == pytest.approx(0.02075)


def test_gait_action_disabled_runs_at_nominal(cfg):
    off = dataclasses.replace(cfg, gait_action_enabled=False)
    p, f, _ = runtime.post_process_gait(off, 3.0, runtime.initial_state(off).gait_buffer_hz, 0.5)
    assert f == pytest.approx(1.0) and p == pytest.approx(0.52)


def test_history_fill_and_push():
    a, b = np.full(106, 1.0, np.float32), np.full(106, 2.0, np.float32)
    h = runtime.push_history(np.zeros((0, 106), np.float32), a, 3)
    assert h.shape == (3, 106) and np.all(h == 1.0)
    h = runtime.push_history(h, b, 3)
    np.testing.assert_array_equal(h[:, 0], [1.0, 1.0, 2.0])  # oldest first


def test_assemble_o_pro_layout_and_targets(cfg):
    q = np.asarray(cfg.default_pose_rad, np.float32) + 0.1
    pro = runtime.Proprio(command=np.array([0.5, 0, 0.2]), base_ang_vel_rad_s=np.array([1.0, 2, 3]),
                          base_quat_wxyz=np.array([1.0, 0, 0, 0]), joint_pos_rad=q,
                          joint_vel_rad_s=np.arange(31, dtype=np.float32))
    prev = np.linspace(-1, 1, 32).astype(np.float32)
    o = runtime.assemble_o_pro(cfg, pro, prev, 1.2, 0.25)
    assert o.shape == (106,)
    np.testing.assert_allclose(o[:9], [0.5, 0, 0.2, 1, 2, 3, 0, 0, -1], atol=1e-7)
    np.testing.assert_allclose(o[9:40], 0.1, atol=1e-6)
    np.testing.assert_allclose(o[40:71], np.arange(31))
    np.testing.assert_allclose(o[71:103], prev)
    np.testing.assert_allclose(o[103:], [1.2, 1.0, 0.0], atol=1e-7)  # sin/cos of 2 pi 0.25
    off = dataclasses.replace(cfg, gait_clock_observed=False)
    np.testing.assert_array_equal(runtime.assemble_o_pro(off, pro, prev, 1.2, 0.25)[103:], 0.0)
    a = np.zeros(32, np.float32)
    a[3] = 1.0
    t = runtime.action_to_targets(cfg, a)
    assert t[3] == pytest.approx(cfg.default_pose_rad[3] + 0.25) and t[0] == pytest.approx(
        cfg.default_pose_rad[0])
    tau = runtime.pd_torque(cfg, t, np.asarray(cfg.default_pose_rad), np.zeros(31))
    assert tau[3] == pytest.approx(min(cfg.kp_nm_per_rad[3] * 0.25, cfg.torque_limit_nm[3]))


# --------------------------------------------------------------------------------------------------------
# A real exported bundle (small random networks)
# --------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    out = tmp_path_factory.mktemp("bundle")
    cfg = export.default_deploy_config(history_length=H, action_scale_rad=0.25,
                                       camera_config=camera.CameraConfig(width_px=16, height_px=8))
    net_cfg = networks.NetworkConfig(pri_encoder_hidden=(16,), pro_encoder_hidden=(16,),
                                     per_encoder_hidden=(16,),
                                     head_hidden=(16,), critic_hidden=(8,), pri_latent_dim=8,
                                     per_latent_dim=8)
    dims = {"o_pro": 106, "o_pro_noisy": 106, "o_pri": 74, "height_gt": 425, "height_noisy": 425,
            "o_his": H * 106}
    params = networks.init_params(net_cfg, {k: jnp.zeros((d,)) for k, d in dims.items()}, jax.random.key(0))
    rng = np.random.default_rng(0)
    mean = {k: (0.1 * rng.normal(size=d)).astype(np.float32) for k, d in dims.items()}
    std = {k: (0.5 + rng.random(d)).astype(np.float32) for k, d in dims.items()}
    pfn = export.student_policy_fn(net_cfg, params, mean, std, 10.0)
    ucfg = unet.UNetConfig(features=(8, 16))
    ufn = export.unet_height_fn(unet.make_apply_fn(ucfg), unet.init_params(ucfg, jax.random.key(1)))
    pin = {"o_his": rng.normal(size=(2, H * 106)), "height": -0.9 + 0.1 * rng.normal(size=(2, 425)),
           "o_pro": rng.normal(size=(2, 106))}
    uin = {"raw_height_m": -0.9 + 0.05 * rng.normal(size=(2, 25, 17)),
           "mask": (rng.random((2, 25, 17)) > 0.3).astype(np.float32)}
    metrics = export.export_bundle(out, cfg, pfn, ufn, pin, uin)
    return out, cfg, pfn, ufn, metrics


def test_bundle_parity_metrics(bundle):
    _, _, _, _, m = bundle
    assert m["policy_fp32_max_abs_err"] <= 1e-5 and m["unet_fp32_max_abs_err"] <= 1e-5
    assert m["policy_fp16_max_abs_err"] <= export.FP16_TOLERANCE_ABS
    assert m["unet_fp16_max_abs_err"] <= export.FP16_TOLERANCE_ABS


def test_onnx_metadata_carries_deploy_config(bundle):
    import json

    import onnx

    out, cfg, *_ = bundle
    meta = export.get_metadata(onnx.load(out / cfg.policy_onnx))
    assert json.loads(meta["gaphl.deploy_config"]) == cfg.to_json_dict()
    assert meta["gaphl.observation_normalization"] == "in_graph" and meta["gaphl.role"] == "student_policy"


def test_runtime_tick_matches_jax_and_advances_state(bundle):
    out, cfg, pfn, ufn, _ = bundle
    rt = runtime.DeployRuntime(out)
    intr = rt.intr
    # flat ground 0.8 m below a level camera: depth 0.8 everywhere
    depth = np.full((intr.height_px, intr.width_px), 0.8, np.float32)
    pro = runtime.Proprio(command=np.array([0.5, 0, 0]), base_ang_vel_rad_s=np.zeros(3),
                          base_quat_wxyz=np.array([1.0, 0, 0, 0]),
                          joint_pos_rad=np.asarray(cfg.default_pose_rad),
                          joint_vel_rad_s=np.zeros(31))
    o1 = rt.step(depth, pro)
    # raw map: ground is 0.8 m below the camera, which is DEPTH_CAMERA_BELOW_BASE_M below the base
    expect = -(0.8 + rc.DEPTH_CAMERA_BELOW_BASE_M)
    np.testing.assert_allclose(o1.raw_height_m[o1.mask], expect, atol=1e-5)
    assert o1.mask.any()
    h_ref = np.asarray(ufn(o1.raw_height_m[None], o1.mask[None].astype(np.float32)))[0]
    np.testing.assert_allclose(o1.height_m, h_ref, atol=1e-5)
    a_ref = np.asarray(pfn(o1.o_his[None], o1.height_m.reshape(1, -1), o1.o_pro[None]))[0]
    np.testing.assert_allclose(o1.action, a_ref, atol=1e-5)
    np.testing.assert_allclose(o1.o_his, np.tile(o1.o_pro, H))  # first tick: history = copies
    assert rt.state.tick == 1 and np.array_equal(rt.state.prev_action, o1.action)
    o2 = rt.step(depth, pro)
    np.testing.assert_allclose(o2.o_pro[71:103], o1.action)  # previous action enters the next observation
    np.testing.assert_allclose(o2.o_his[-106:], o2.o_pro)
    with pytest.raises(ValueError, match="NaN"):
        rt.step(np.full_like(depth, np.nan), pro)


def test_sim2sim_runs_briefly_on_both_courses(bundle):
    out, *_ = bundle
    rt = runtime.DeployRuntime(out)
    for course in sim2sim.COURSES:
        res, rec = sim2sim.run_episode(rt, sim2sim.Sim2SimConfig(course=course, duration_s=0.4),
                                       record_ticks=2)
        assert 1 <= res.num_ticks <= 20 and np.isfinite(res.distance_m)
        assert len(rec) == 2 and rec[0]["depth_m"].shape == (8, 16)
        assert 0.0 < res.mean_valid_cell_fraction <= 1.0  # the camera sees the ground
        assert abs(res.lateral_m) < 0.5 and abs(res.yaw_deg) < 45.0  # 0.4 s from the spawn pose, facing +x
        assert 0.0 <= res.leg_contact_s <= res.time_s


@pytest.mark.slow  # compiles GaphlEnv reset + step (MJX), minutes on the CI CPU
def test_observation_assembly_equals_env(cfg):
    from gaphl.sim import env as env_lib

    ecfg = dataclasses.replace(env_lib.default_config(), observation_noise_enabled=False,
                               randomization_enabled=False)
    env = env_lib.GaphlEnv(ecfg)
    dcfg = dataclasses.replace(cfg, history_length=env_lib.HISTORY_LENGTH,
                               action_scale_rad=(ecfg.action_scale_rad,) * 31)
    state = jax.jit(env.reset)(jax.random.key(0))
    action = 0.3 * jnp.sin(jnp.arange(32.0))
    state = jax.jit(env.step)(state, action)

    def proprio(s):
        d, i = s.pipeline_state, s.info
        return runtime.Proprio(command=np.asarray(i["command"]), base_ang_vel_rad_s=np.asarray(d.qvel[3:6]),
                               base_quat_wxyz=np.asarray(d.qpos[3:7]),
                               joint_pos_rad=np.asarray(d.qpos[env.joint_qpos_adr]),
                               joint_vel_rad_s=np.asarray(d.qvel[env.joint_dof_adr]))

    # the runtime's state after acting `action` once from reset
    st = runtime.initial_state(dcfg)
    phase, f_hz, buf = runtime.post_process_gait(dcfg, float(action[31]), st.gait_buffer_hz, st.phase)
    o_pro = runtime.assemble_o_pro(dcfg, proprio(state), np.asarray(action), f_hz, phase)
    np.testing.assert_allclose(o_pro, np.asarray(state.obs["o_pro"]), atol=1e-5)
    np.testing.assert_allclose(phase, float(state.info["gait_phase"]), atol=1e-6)


def test_leg_contact_is_a_thigh_or_shin_at_the_terrain_not_a_foot(bundle):
    out, *_ = bundle
    rt = runtime.DeployRuntime(out)
    loop = native_loop.NativeLoop(mujoco.MjModel.from_xml_string(sim2sim.course_model_xml("flat")), rt)
    loop.reset()
    ticks = [loop.tick((0.0, 0.0, 0.0)) for _ in range(5)]  # standing: the soles on the ground
    assert loop.data.ncon > 0 and not loop.leg_on_terrain() and not any(t.leg_contact for t in ticks)
    loop.data.qpos[2] = 0.25  # the pelvis 25 cm above the ground: the thighs and shins through it
    mujoco.mj_forward(loop.model, loop.data)
    assert loop.leg_on_terrain()


def test_heading_hold_steers_back_to_the_spawn_heading_within_its_bound():
    held = sim2sim.Sim2SimConfig(command=(0.5, 0.0, 0.2))
    assert sim2sim.heading_hold_command(held, 0.3) == (0.5, 0.0, 0.2)  # off: the command's own yaw rate
    hold = dataclasses.replace(held, heading_hold_per_s=0.5, heading_hold_max_yaw_rate_rad_s=1.0)
    assert sim2sim.heading_hold_command(hold, 0.3)[2] == pytest.approx(-0.15)  # 0.5 /s x (0 - 0.3 rad)
    assert sim2sim.heading_hold_command(hold, -3.0)[2] == pytest.approx(1.0)  # 1.5 rad/s, bounded
    assert sim2sim.heading_hold_command(hold, 3.0 * np.pi / 2)[2] == pytest.approx(0.25 * np.pi)  # wrapped
