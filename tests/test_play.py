"""gaphl.evaluation.play: scripted keys drive the command the deploy runtime feeds the policy; reset, terrain
cycling, the headless fallback and --record.

The bundle is real (deploy.json, checksums, ONNX files loaded by DeployRuntime) but its two networks are
hand-written ONNX graphs (policy: action = 0.1 tanh(o_pro W); U-Net: height = raw height), built with
onnx.helper in milliseconds: exporting even tiny JAX networks takes over a minute on the CI CPU."""

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from gaphl.deploy import bundle as B
from gaphl.deploy import export, native_loop
from gaphl.deploy.runtime import DeployRuntime
from gaphl.evaluation import play, video
from gaphl.perception import camera

HISTORY = 2


def write_fake_bundle(folder):
    cfg = export.default_deploy_config(history_length=HISTORY, action_scale_rad=0.25,
                                       camera_config=camera.CameraConfig(width_px=16, height_px=8))
    n_his, n_height, n_pro = cfg.policy_input_names
    w = (0.05 * np.random.default_rng(0).normal(size=(cfg.o_pro_dim, 32))).astype(np.float32)
    f32 = TensorProto.FLOAT
    policy = helper.make_graph(
        [helper.make_node("MatMul", [n_pro, "w"], ["z"]), helper.make_node("Tanh", ["z"], ["t"]),
         helper.make_node("Mul", ["t", "scale"], [cfg.policy_output_names[0]])],
        "fake_policy",
        [helper.make_tensor_value_info(n_his, f32, [1, HISTORY * cfg.o_pro_dim]),
         helper.make_tensor_value_info(n_height, f32, [1, 425]),
         helper.make_tensor_value_info(n_pro, f32, [1, cfg.o_pro_dim])],
        [helper.make_tensor_value_info(cfg.policy_output_names[0], f32, [1, 32])],
        initializer=[helper.make_tensor("w", f32, w.shape, w.ravel()),
                     helper.make_tensor("scale", f32, [], [0.1])])
    n_raw, n_mask = cfg.unet_input_names
    unet = helper.make_graph(
        [helper.make_node("Identity", [n_raw], [cfg.unet_output_names[0]])], "fake_unet",
        [helper.make_tensor_value_info(n_raw, f32, [1, 25, 17]),
         helper.make_tensor_value_info(n_mask, f32, [1, 25, 17])],
        [helper.make_tensor_value_info(cfg.unet_output_names[0], f32, [1, 25, 17])])
    folder.mkdir(parents=True, exist_ok=True)
    for graph, names in ((policy, (cfg.policy_onnx, cfg.policy_fp16_onnx)),
                         (unet, (cfg.unet_onnx, cfg.unet_fp16_onnx))):
        model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", export.ONNX_OPSET)])
        model.ir_version = 8
        onnx.checker.check_model(model)
        for name in names:
            onnx.save(model, folder / name)
    B.write_deploy_json(folder, cfg)
    B.write_checksums_file(folder, cfg.onnx_files + (B.DEPLOY_JSON,))
    return folder


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory):
    return write_fake_bundle(tmp_path_factory.mktemp("play") / "out" / "deploy")


@pytest.fixture()
def loop(bundle_dir):
    return play.PlayLoop(DeployRuntime(bundle_dir), terrain="flat", command=(0.5, 0.0, 0.0))


def test_resolve_bundle_accepts_bundle_and_stage05_folder_and_explains_policy_folders(bundle_dir, tmp_path):
    assert play.resolve_bundle(bundle_dir) == bundle_dir
    assert play.resolve_bundle(bundle_dir.parent) == bundle_dir  # stage 05's output folder
    (tmp_path / "sts").mkdir()
    (tmp_path / "sts" / "policy.json").write_text("{}")
    with pytest.raises(SystemExit, match="stage 05"):
        play.resolve_bundle(tmp_path / "sts")
    with pytest.raises(SystemExit, match="no deploy bundle"):
        play.resolve_bundle(tmp_path / "missing")


def test_keys_change_the_command_the_policy_sees(loop):
    out = loop.tick()
    np.testing.assert_allclose(out.o_pro[:3], [0.5, 0.0, 0.0], atol=1e-6)  # o_pro starts with the command
    script = {3: [play.KEY_UP, play.KEY_UP], 6: [play.KEY_LEFT],
              9: [play.KEY_DOWN, play.KEY_RIGHT, play.KEY_RIGHT],
              12: [ord("x")]}  # an unbound key changes nothing
    expected = {2: (0.5, 0.0), 5: (0.7, 0.0), 8: (0.7, 0.1), 11: (0.6, -0.1), 14: (0.6, -0.1)}
    seen = {}
    for i in range(15):
        for key in script.get(i, []):
            loop.handle_key(key)
        out = loop.tick()
        seen[i] = out
        if i in expected:
            vx, yaw = expected[i]
            np.testing.assert_allclose(out.o_pro[:3], [vx, 0.0, yaw], atol=1e-6)
            np.testing.assert_allclose(out.o_his[-loop.runtime.cfg.o_pro_dim:][:3], [vx, 0.0, yaw], atol=1e-6)
    assert not np.allclose(seen[2].action, seen[5].action)  # a different command, a different action
    rows = dict(loop.overlay_rows())
    assert "+0.60 m/s" in rows["command"] and "-0.10 rad/s" in rows["command"]
    assert rows["gait"].endswith("Hz") and np.isfinite(loop.measured).all()


def test_command_keys_saturate(loop):
    for _ in range(40):
        loop.handle_key(play.KEY_UP)
        loop.handle_key(play.KEY_RIGHT)
    assert loop.command[0] == pytest.approx(play.VX_LIMIT_M_S) and loop.command[2] == pytest.approx(
        -play.YAW_LIMIT_RAD_S)


def test_reset_restores_spawn_and_runtime_state(loop):
    q0 = loop.data.qpos.copy()
    for _ in range(10):
        loop.tick()
    assert loop.runtime.state.tick == 10 and not np.allclose(loop.data.qpos, q0)
    loop.handle_key(play.KEY_R)
    np.testing.assert_allclose(loop.data.qpos, q0)
    assert loop.runtime.state.tick == 0 and loop.time_s == 0.0
    assert loop.command[0] == pytest.approx(0.5)  # the command is the user's; reset keeps it


def test_terrain_key_cycles_and_rebuilds_the_model(loop):
    loop.model_changed = False
    old = loop.model
    loop.handle_key(play.KEY_T)
    assert loop.terrain_name == play.PLAY_TERRAINS[1] and loop.model is not old and loop.model_changed
    assert loop.spawn_z_m > 0.8  # on the ground of the stairs course
    loop.tick()
    assert loop.runtime.state.tick == 1


def test_viewer_without_display_prints_hint_and_exits_2(bundle_dir, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert play.main(play.Args(policy=bundle_dir)) == 2
    out = capsys.readouterr().out
    assert "--record out.mp4" in out and out.count("\n") == 1


def test_record_writes_mp4(bundle_dir, tmp_path):
    if video.pick_backend() is None:
        pytest.skip(video.NO_BACKEND_MESSAGE)
    path = tmp_path / "walk.mp4"
    assert play.main(play.Args(policy=bundle_dir, record=path, seconds=0.4)) == 0
    frames, fps = video.read_mp4(path)
    assert frames.shape == (20, 320, 480, 3) and fps == pytest.approx(50.0)


def test_native_loop_checks_decimation_spawns_and_detects_falls(loop):
    assert native_loop.control_decimation(0.02, 0.005) == 4
    with pytest.raises(ValueError, match="not a multiple"):
        native_loop.control_decimation(0.021, 0.005)
    native = loop.native
    np.testing.assert_allclose(native.data.qpos[:7], [0.0, 0.0, loop.spawn_z_m, 1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(native.data.qpos[native.joint_qpos], loop.runtime.cfg.default_pose_rad)
    assert not native.fallen()
    d = native.data
    d.qpos[2] = 0.3  # base 0.3 m above the flat ground: below 0.45 m
    assert native.base_height_above_terrain_m() == pytest.approx(0.3, abs=1e-6) and native.fallen()
    d.qpos[2] = loop.spawn_z_m
    d.qpos[3:7] = (np.cos(0.6), np.sin(0.6), 0.0, 0.0)  # rolled 1.2 rad: past 1.0 rad
    assert native.fallen()
    d.qpos[3:7] = (np.cos(0.4), np.sin(0.4), 0.0, 0.0)  # 0.8 rad
    assert not native.fallen()
    d.qpos[0] = np.nan
    assert native.fallen()


def test_native_loop_steps_the_bundles_pd_law_in_mujocos_actuators(bundle_dir):
    """The loop steps a PD copy of its model (gaphl.sim.mujoco_pd, the env's native stepping code): MuJoCo's
    actuator force at a state equals the deploy runtime's torque-limited PD law there, saturation included;
    the model it was given is left as it was."""
    import mujoco

    from gaphl.deploy.runtime import pd_torque

    runtime = DeployRuntime(bundle_dir)
    given = video.render_model_with_terrain(np.zeros((0, 3)), np.zeros((0, 3)))
    motors = given.actuator_gaintype.copy()
    native = native_loop.NativeLoop(given, runtime)
    np.testing.assert_array_equal(given.actuator_gaintype, motors)
    native.reset()
    d, cfg = native.data, runtime.cfg
    rng = np.random.default_rng(0)
    d.qpos[native.joint_qpos] += rng.uniform(-0.2, 0.2, len(native.joint_qpos))
    d.qvel[native.joint_dof] = rng.uniform(-3.0, 3.0, len(native.joint_dof))
    target = np.asarray(cfg.default_pose_rad) + rng.uniform(-0.3, 0.3, len(native.joint_qpos))
    target[0] += 50.0  # far past the torque limit: clipped at it
    d.ctrl[native.act_of_joint] = target
    mujoco.mj_forward(native.model, d)
    want = pd_torque(cfg, target, d.qpos[native.joint_qpos], d.qvel[native.joint_dof])
    assert want[0] == pytest.approx(cfg.torque_limit_nm[0])
    np.testing.assert_allclose(d.actuator_force[native.act_of_joint], want, rtol=1e-9, atol=1e-9)


def test_a_blown_up_tick_is_a_fall_not_a_jump_back_to_qpos0(loop):
    """MuJoCo's auto-reset is off in the loop's model: a tick from a huge joint velocity ends with a NaN qpos
    and a fall (before, MuJoCo reset such a simulation to qpos0 silently: a standing robot at the origin)."""
    native = loop.native
    native.reset(loop.spawn_z_m)
    native.data.qvel[:] = 1e30
    tick = native.tick((0.5, 0.0, 0.0))
    assert tick.fell and not np.all(np.isfinite(native.data.qpos))
    native.reset(loop.spawn_z_m)
    assert not native.tick((0.5, 0.0, 0.0)).fell
