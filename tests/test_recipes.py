"""Walking recipe: new reward terms, schedules, gains and presets, by hand-computed values."""

import dataclasses
import json
import math

import jax.numpy as jnp
import numpy as np
import pytest

from gaphl.rl import ppo, recipes
from gaphl.sim import rewards as R
from gaphl.sim.robot import constants as rc
from tests.test_rewards import PARAMS, make


def _params(**kw):
    return dataclasses.replace(PARAMS, **kw)


def test_swing_height_target_follows_the_clock():
    p = _params(swing_height_m=0.1, stance_fraction=0.5)
    # phase 0.75: left leg mid-swing (s = 0.5 -> h), right leg (phase 0.25) in stance
    np.testing.assert_allclose(R.swing_height_target_m(jnp.float32(0.75), jnp.bool_(False), p), [0.1, 0.0],
                               atol=1e-6)
    # phase 0.625: left at s = 0.25 -> h sin(pi/4)
    np.testing.assert_allclose(R.swing_height_target_m(jnp.float32(0.625), jnp.bool_(False), p),
                               [0.1 * math.sin(math.pi / 4), 0.0], atol=1e-6)
    np.testing.assert_allclose(R.swing_height_target_m(jnp.float32(0.75), jnp.bool_(True), p), [0.0, 0.0])


def test_feet_swing_height_reward():
    p = _params(swing_height_m=0.1, swing_height_sigma_m=0.05)
    fn = R.REWARD_TERMS["feet_swing_height"][0]
    walking = dict(command=[0.5, 0.0, 0.0], gait_phase=0.75)
    assert float(fn(make(foot_height_m=[0.1, 0.0], **walking), p)) == pytest.approx(1.0)
    # both feet down mid-swing: err 0.1 on the left -> exp(-0.01 / 0.0025)
    assert float(fn(make(foot_height_m=[0.0, 0.0], **walking), p)) == pytest.approx(math.exp(-4.0), rel=1e-5)
    # stand command: target both feet down
    assert float(fn(make(foot_height_m=[0.0, 0.0], gait_phase=0.75), p)) == pytest.approx(1.0)


def test_alive_and_paper_terms():
    assert float(R.REWARD_TERMS["alive"][0](make(), PARAMS)) == 1.0
    assert len(R.PAPER_TERMS) == 27
    assert set(R.REWARD_TERMS) - set(R.PAPER_TERMS) == {
        "feet_swing_height", "alive", "low_speed", "foot_clearance", "tracking_ang_vel_mean"}
    assert all(R.default_scales()[n] == 0.0 for n in R.EXTRA_TERMS)


def test_foothold_terms_gated_by_edges():
    x = make(stance=[1.0, 1.0], foot_contact=[1.0, 1.0], hold_dist_sq_m2=[0.0, 0.0],
             sole_unevenness_m=[0.0, 0.0],
             foot_near_edge=[1.0, 0.0])
    assert float(R.feet_hold(x, PARAMS)) == pytest.approx(2.0)  # paper: every stance foot
    gated = _params(foothold_needs_edge=True)
    assert float(R.feet_hold(x, gated)) == pytest.approx(1.0)  # only the foot near an edge
    assert float(R.feet_stair_flat(x, gated)) == pytest.approx(1.0)


def test_curriculum_update_and_penalty_scale():
    cfg = ppo.PPOConfig(curriculum="performance", curriculum_step=0.25, curriculum_min_tracking=0.6,
                        curriculum_min_survival=0.9, penalty_scale_start=0.2)
    assert float(ppo.curriculum_update(0.5, 0.7, 0.95, cfg)) == 0.75
    assert float(ppo.curriculum_update(0.5, 0.5, 0.95, cfg)) == 0.5  # tracking too low: hold
    assert float(ppo.curriculum_update(0.5, 0.7, 0.8, cfg)) == 0.5  # falling too often: hold
    assert float(ppo.curriculum_update(0.9, 0.7, 0.95, cfg)) == 1.0  # capped
    assert float(ppo.curriculum_penalty_scale(0, 0.5, cfg)) == pytest.approx(0.2 + 0.8 * 0.5)
    it_cfg = ppo.PPOConfig(penalty_scale_start=0.1, penalty_ramp_iterations=100)
    assert float(ppo.curriculum_penalty_scale(50, 0.0, it_cfg)) == pytest.approx(0.55)


def test_performance_gate_opens_once_and_ramps():
    cfg = ppo.PPOConfig(gate_mode="performance", gate_start_iteration=10, gate_ramp_iterations=4,
                        gate_min_terrain_level=3.0, student_ratio_max=0.5, num_envs=8)
    closed = ppo.GATE_CLOSED
    assert int(ppo.gate_update(closed, 20, 1.0, 2.9, cfg)) == closed  # level too low
    assert int(ppo.gate_update(closed, 5, 1.0, 4.0, cfg)) == closed  # before the minimum iteration
    assert int(ppo.gate_update(closed, 20, 0.9, 4.0, cfg)) == closed  # curriculum not done
    assert int(ppo.gate_update(closed, 20, 1.0, 4.0, cfg)) == 21
    assert int(ppo.gate_update(21, 30, 1.0, 0.0, cfg)) == 21  # stays open
    assert float(ppo.student_ratio(23, cfg, gate_start=21)) == pytest.approx(0.25)
    assert float(ppo.student_ratio(23, cfg, gate_start=closed)) == 0.0


def test_soft_gains_are_stable_explicit_pd():
    kp, kd = rc.pd_gains("soft")
    legs = list(rc.LEG_JOINT_IDS)
    assert kp[rc.JOINT_NAMES.index("left_knee")] == 200.0 and kp[
        rc.JOINT_NAMES.index("right_ankle_pitch")] == 40.0
    np.testing.assert_array_equal(kp[list(rc.UPPER_BODY_JOINT_IDS)],
                                  rc.KP_NM_PER_RAD[list(rc.UPPER_BODY_JOINT_IDS)])
    assert np.all(kp[legs] <= rc.KP_NM_PER_RAD[legs])
    # kd dt / I < 2 with I the joint's armature alone (the lightest possible link)
    for name in ("soft", "stiff"):
        _, kd_ = rc.pd_gains(name)
        assert np.all(kd_ * rc.PHYSICS_DT_S / rc.ARMATURE_KG_M2 < 2.0), name
    with pytest.raises(ValueError, match="unknown PD gain table"):
        rc.pd_gains("medium")


def test_recipes_presets_and_flag_conflicts():
    paper, flat, terrain = (recipes.get(n) for n in ("paper", "walk_flat", "walk_terrain"))
    assert paper.env.only_positive_rewards and paper.env.pd_gains == "stiff"
    assert paper.env.reward_scales == R.default_scales()
    assert not flat.env.only_positive_rewards and flat.env.plane_only and flat.env.terrain_types == ("flat",)
    stairs = sum(t.startswith("pyramid_stairs")
                 for t in terrain.env.terrain_types) / len(terrain.env.terrain_types)
    assert stairs >= 0.4 and terrain.env.initial_level_max == 2 and not terrain.env.plane_only
    cfg = recipes.apply(flat, "ppo", ppo.PPOConfig(), ppo.PPOConfig())
    assert cfg.curriculum == "performance" and cfg.gate_mode == "performance"
    with pytest.raises(ValueError, match="contradicts recipe 'walk_flat'"):
        recipes.apply(flat, "ppo", ppo.PPOConfig(curriculum="iterations", penalty_scale_start=0.5),
                      ppo.PPOConfig())
    with pytest.raises(ValueError, match="unknown recipe"):
        recipes.get("run_fast")


def test_env_config_round_trips_through_json():
    for name in recipes.RECIPES:
        cfg = recipes.get(name).env
        back = recipes.env_config_from_dict(json.loads(json.dumps(recipes.env_config_to_dict(cfg))))
        assert back == cfg, name
    with pytest.raises(ValueError, match="unknown keys"):
        recipes.env_config_from_dict({"warp_speed": 9})


def test_forward_progress_by_hand():
    cmd = [0.5, 0.0, 0.0]
    # sideways
    assert float(R.forward_progress(make(command=cmd, base_lin_vel_yaw=[0.0, 0.3, 0.0]), PARAMS)) == 0.0
    assert float(R.forward_progress(make(command=cmd, base_lin_vel_yaw=[0.25, 0.0, 0.0]), PARAMS)) == \
        pytest.approx(0.5)
    # capped
    assert float(R.forward_progress(make(command=cmd, base_lin_vel_yaw=[0.9, 0.0, 0.0]), PARAMS)) == 1.0
    assert float(R.forward_progress(make(command=cmd, base_lin_vel_yaw=[-0.3, 0.0, 0.0]), PARAMS)) == 0.0
    # diagonal command (0.3, 0.4): |c| = 0.5; v = (0.3, 0) -> along = 0.3 * 0.6 = 0.18 -> 0.36
    x = make(command=[0.3, 0.4, 0.0], base_lin_vel_yaw=[0.3, 0.0, 0.0])
    assert float(R.forward_progress(x, PARAMS)) == pytest.approx(0.36, rel=1e-5)
    assert float(R.forward_progress(make(command=[0.05, 0.0, 0.5]), PARAMS)) == 1.0  # stand command: no gate


def test_marching_in_place_earns_no_gait_reward_when_gated():
    """The walk_flat_v2 gate: a robot whose clock swing is perfect but which does not move earns nothing from
    feet_swing_height / feet_air_time; walking at half the command earns half."""
    p = _params(swing_height_m=0.1, swing_height_sigma_m=0.05, gait_rewards_need_progress=True)
    march = dict(command=[0.5, 0.0, 0.0], gait_phase=0.75, foot_height_m=[0.1, 0.0])
    # ungated
    assert float(R.feet_swing_height(make(**march), _params(swing_height_m=0.1))) == pytest.approx(1.0)
    assert float(R.feet_swing_height(make(**march), p)) == 0.0
    assert float(R.feet_swing_height(make(**march, base_lin_vel_yaw=[0.25, 0.0, 0.0]),
                                     p)) == pytest.approx(0.5)
    # single stance, air 0.3 s / contact 0.2 s -> min 0.2, times progress 0.5
    air = dict(command=[0.5, 0.0, 0.0], foot_contact=[1.0, 0.0], foot_contact_time_s=[0.2, 0.0],
               foot_air_time_s=[0.0, 0.3])
    assert float(R.feet_air_time(make(**air), p)) == 0.0
    assert float(R.feet_air_time(make(**air, base_lin_vel_yaw=[0.25, 0.0, 0.0]), p)) == pytest.approx(0.1)


def test_low_speed_is_humanoid_gyms_form():
    fn = R.REWARD_TERMS["low_speed"][0]
    c = [0.6, 0.0, 0.0]
    assert float(fn(make(command=c, base_lin_vel_yaw=[0.1, 0, 0]), PARAMS)) == -1.0  # < 0.3
    # in [0.3, 0.72]
    assert float(fn(make(command=c, base_lin_vel_yaw=[0.5, 0, 0]), PARAMS)) == pytest.approx(1.2)
    assert float(fn(make(command=c, base_lin_vel_yaw=[0.9, 0, 0]), PARAMS)) == 0.0  # faster than 1.2 x
    assert float(fn(make(command=c, base_lin_vel_yaw=[-0.4, 0, 0]), PARAMS)) == -2.0  # wrong sign
    assert float(fn(make(command=[-0.6, 0, 0], base_lin_vel_yaw=[-0.5, 0, 0]), PARAMS)) == pytest.approx(1.2)
    assert float(fn(make(command=[0.08, 0, 0], base_lin_vel_yaw=[0.0, 0, 0]), PARAMS)) == 0.0  # |c_x| <= 0.1


@pytest.mark.parametrize("name", ["walk_flat_v2", "walk_flat_v2_noclock", "walk_terrain_v2",
                                  "walk_terrain_v2_noclock", "walk_terrain_v3_noclock"])
def test_v2_recipes_pay_tracking_twice_the_gait_shaping(name):
    env = recipes.get(name).env
    s = env.reward_scales
    gait = sum(max(s[n], 0.0) for n in recipes.GAIT_SHAPING_TERMS)
    assert s["tracking_lin_vel"] >= 2.0 * gait > 0
    assert env.gait_rewards_need_progress and s["low_speed"] > 0
    assert set(recipes.GAIT_SHAPING_TERMS) == set(R.PROGRESS_GATED_TERMS)
    if name.endswith("noclock"):
        assert s["feet_swing_height"] == 0.0 and s["contact_swing_track"] == 0.0
    # the v2 config survives the policy folder's JSON
    back = recipes.env_config_from_dict(json.loads(json.dumps(recipes.env_config_to_dict(env))))
    assert back == env


def test_walk_terrain_v3_is_v2_noclock_with_foot_clearance_only():
    v2, v3 = recipes.get("walk_terrain_v2_noclock"), recipes.get("walk_terrain_v3_noclock")
    assert v3.env.reward_scales["foot_clearance"] == recipes.FOOT_CLEARANCE_SCALE < 0
    assert v2.env.reward_scales["foot_clearance"] == 0.0
    assert dataclasses.replace(v3.env, reward_scales=v2.env.reward_scales) == v2.env
    assert v3.ppo == v2.ppo and v3.network == v2.network
    # an older policy folder's env config (no foot_clearance key, no clearance_height_m) loads with it off
    old = recipes.env_config_to_dict(v2.env)
    old.pop("clearance_height_m")
    old["reward_scales"] = {k: v for k, v in old["reward_scales"].items() if k != "foot_clearance"}
    assert recipes.env_config_from_dict(old) == v2.env


def test_walk_terrain_v5_is_v4_limits_with_the_stop_termination_only():
    v4, v5 = recipes.get("walk_terrain_v4_limits_noclock"), recipes.get("walk_terrain_v5_stop_noclock")
    assert v5.env.terminate_past_joint_stop and not v4.env.terminate_past_joint_stop
    assert not recipes.get("paper").env.terminate_past_joint_stop  # the paper's preset only penalizes
    assert dataclasses.replace(v5.env, terminate_past_joint_stop=False) == v4.env
    assert v5.ppo == v4.ppo and v5.network == v4.network
    old = recipes.env_config_to_dict(v4.env)  # a policy folder from before the flag loads with it off
    old.pop("terminate_past_joint_stop")
    assert recipes.env_config_from_dict(old) == v4.env


def test_walk_terrain_v6_is_v4_limits_with_stiff_stops_and_v6_stop_adds_the_termination():
    v4 = recipes.get("walk_terrain_v4_limits_noclock")
    v6, v6s = recipes.get("walk_terrain_v6_stiff_noclock"), recipes.get("walk_terrain_v6_stiff_stop_noclock")
    assert v4.env.joint_limit_timeconst_s == 0.02 == recipes.get("paper").env.joint_limit_timeconst_s
    assert v6.env.joint_limit_timeconst_s == 0.01 == v6s.env.joint_limit_timeconst_s
    assert dataclasses.replace(v6.env, joint_limit_timeconst_s=0.02) == v4.env
    assert dataclasses.replace(v6s.env, terminate_past_joint_stop=False) == v6.env
    assert v6.ppo == v6s.ppo == v4.ppo and v6.network == v4.network
    old = recipes.env_config_to_dict(v4.env)  # a policy folder from before the field loads with 0.02
    old.pop("joint_limit_timeconst_s")
    assert recipes.env_config_from_dict(old) == v4.env


def test_walk_terrain_v7_judges_leg_contacts_by_termination_or_by_a_5x_penalty():
    v6s = recipes.get("walk_terrain_v6_stiff_stop_noclock")
    leg, pen = recipes.get("walk_terrain_v7_leg_noclock"), recipes.get("walk_terrain_v7_legpen_noclock")
    assert leg.env.terminate_leg_contact and not pen.env.terminate_leg_contact
    assert not v6s.env.terminate_leg_contact
    assert not recipes.get("paper").env.terminate_leg_contact
    assert dataclasses.replace(leg.env, terminate_leg_contact=False) == v6s.env
    tracking = pen.env.reward_scales["tracking_lin_vel"]
    assert pen.env.reward_scales["undesired_contacts"] == -10.0 == -5 * tracking
    assert v6s.env.reward_scales["undesired_contacts"] == -1.5
    assert dataclasses.replace(pen.env, reward_scales=v6s.env.reward_scales) == v6s.env
    assert leg.ppo == pen.ppo == v6s.ppo and leg.network == pen.network == v6s.network
    old = recipes.env_config_to_dict(v6s.env)  # a policy folder from before the flag loads with it off
    old.pop("terminate_leg_contact")
    assert recipes.env_config_from_dict(old) == v6s.env


def test_walk_terrain_v8_is_its_source_with_10x_the_torque_limit_penalty():
    for src_name, v8_name in (("walk_terrain_v7_leg_noclock", "walk_terrain_v8_leg_torque_noclock"),
                              ("walk_terrain_v6_stiff_stop_noclock", "walk_terrain_v8_torque_noclock")):
        src, v8 = recipes.get(src_name), recipes.get(v8_name)
        assert src.env.reward_scales["joint_torque_limits"] == -0.01  # the paper's weight
        assert v8.env.reward_scales["joint_torque_limits"] == pytest.approx(-0.1)
        assert dataclasses.replace(v8.env, reward_scales=src.env.reward_scales) == src.env
        assert v8.ppo == src.ppo and v8.network == src.network
    assert recipes.get("walk_terrain_v8_leg_torque_noclock").env.terminate_leg_contact
    assert not recipes.get("walk_terrain_v8_torque_noclock").env.terminate_leg_contact


def test_walk_terrain_v8_student08_is_v8_leg_torque_with_the_student_on_08_of_the_envs():
    src = recipes.get("walk_terrain_v8_leg_torque_noclock")
    arm = recipes.get("walk_terrain_v8_leg_torque_student08_noclock")
    assert arm.env == src.env and arm.network == src.network
    assert "student_ratio_max" not in src.ppo and ppo.PPOConfig().student_ratio_max == 0.5
    assert arm.ppo == {**src.ppo, "student_ratio_max": 0.8}


def test_walk_terrain_v9_yawsharp_is_student08_with_a_4x_sharper_yaw_tracking():
    src = recipes.get("walk_terrain_v8_leg_torque_student08_noclock")
    arm = recipes.get("walk_terrain_v9_yawsharp_noclock")
    assert src.env.yaw_tracking_sharpness == 4.0  # the paper's exp(-4 (w_cmd - w_z)^2)
    assert arm.env.yaw_tracking_sharpness == 16.0
    assert R.reward_params(arm.env).yaw_tracking_sharpness == 16.0  # the term sees it
    assert dataclasses.replace(arm.env, yaw_tracking_sharpness=4.0) == src.env
    assert arm.ppo == src.ppo and arm.network == src.network


def test_walk_terrain_v9_yawmean_is_student08_with_the_gait_cycle_yaw_error_paid_for():
    src = recipes.get("walk_terrain_v8_leg_torque_student08_noclock")
    arm = recipes.get("walk_terrain_v9_yawmean_noclock")
    assert src.env.reward_scales["tracking_ang_vel_mean"] == 0.0
    assert arm.env.reward_scales["tracking_ang_vel_mean"] == 1.0
    assert arm.env.reward_scales["tracking_ang_vel"] == src.env.reward_scales["tracking_ang_vel"] == 1.0
    assert dataclasses.replace(arm.env, reward_scales=src.env.reward_scales) == src.env
    assert arm.env.yaw_error_filter_s == 1.0 and arm.env.yaw_tracking_sharpness == 4.0
    assert arm.ppo == src.ppo and arm.network == src.network


def test_walk_terrain_v10_is_yawmean_with_the_torque_saturation_judged_in_training():
    src = recipes.get("walk_terrain_v9_yawmean_noclock")
    arm = recipes.get("walk_terrain_v10_yawmean_torque_noclock")
    assert not src.env.terminate_torque_saturation and arm.env.terminate_torque_saturation
    assert dataclasses.replace(arm.env, terminate_torque_saturation=False) == src.env
    assert arm.ppo == src.ppo and arm.network == src.network
    # stage 04 judges it itself: its env never ends an episode for it
    from gaphl.evaluation import rollout as er
    judged = er.policy_env_config({"env_config": recipes.env_config_to_dict(arm.env)})
    assert not judged.terminate_torque_saturation
