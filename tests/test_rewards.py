"""Each reward term against hand-computed values on constructed inputs."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gaphl.sim import rewards as R

NJ = 31
DEFAULT = np.linspace(-0.3, 0.3, NJ).astype(np.float32)
PARAMS = R.RewardParams(
    default_pose_rad=DEFAULT,
    joint_pos_soft_lower_rad=np.full(NJ, -1.0, np.float32),
    joint_pos_soft_upper_rad=np.full(NJ, 1.0, np.float32),
    joint_vel_soft_limit_rad_s=np.full(NJ, 10.0, np.float32),
    base_height_target_m=0.8,
    arm_swing_gain=0.5,
)


def make(**kw) -> R.RewardInputs:
    z3, zj, za, z2, z23 = (jnp.zeros(3), jnp.asarray(DEFAULT), jnp.zeros(32), jnp.zeros(2), jnp.zeros((2, 3)))
    base = dict(
        command=z3, base_lin_vel_yaw=z3, base_ang_vel=z3, base_yaw_rate=jnp.float32(0),
        yaw_error_mean_rad_s=jnp.float32(0), base_lin_acc=z3,
        projected_gravity=jnp.array([0.0, 0.0, -1.0]), base_height_over_feet_m=jnp.float32(0.8),
        joint_pos=zj, joint_vel=jnp.zeros(NJ), joint_acc=jnp.zeros(NJ), torque=jnp.zeros(NJ),
        torque_desired=jnp.zeros(NJ), prev_torque=jnp.zeros(NJ), action=za, prev_action=za,
        prev_prev_action=za, gait_violation_hz=jnp.float32(0), stance=z2, foot_contact=z2, foot_force=z23,
        foot_vel=z23, foot_ang_vel=z23, foot_air_time_s=z2, foot_contact_time_s=z2,
        undesired_contact_count=jnp.float32(0), hold_dist_sq_m2=z2, sole_unevenness_m=z2,
        foot_near_edge=z2, foot_height_m=z2, gait_phase=jnp.float32(0),
    )
    base.update({k: jnp.asarray(v, jnp.float32) for k, v in kw.items()})
    return R.RewardInputs(**base)


def val(name, x):
    return float(R.REWARD_TERMS[name][0](x, PARAMS))


def test_tracking_terms():
    x = make(command=[1.0, 0.2, 0.5], base_lin_vel_yaw=[0.5, 0.0, 9.0], base_yaw_rate=0.0)
    assert val("tracking_lin_vel", x) == pytest.approx(math.exp(-4 * (0.25 + 0.04)), rel=1e-5)
    assert val("tracking_ang_vel", x) == pytest.approx(math.exp(-4 * 0.25), rel=1e-5)
    sharp = dataclasses.replace(PARAMS, yaw_tracking_sharpness=16.0)  # 0.5 rad/s off: exp(-16 x 0.25)
    assert float(R.REWARD_TERMS["tracking_ang_vel"][0](x, sharp)) == pytest.approx(math.exp(-4.0), rel=1e-5)
    # the gait-cycle mean of the yaw-rate error: 0.078 rad/s (4.4 deg/s) costs 9 %
    assert val("tracking_ang_vel_mean", make(yaw_error_mean_rad_s=0.078)) == pytest.approx(
        math.exp(-16 * 0.078 ** 2), rel=1e-5)
    assert val("tracking_ang_vel_mean", make(yaw_error_mean_rad_s=-0.25)) == pytest.approx(math.exp(-1.0),
                                                                              rel=1e-5)
    assert val("base_height",
               make(base_height_over_feet_m=0.75)) == pytest.approx(math.exp(-200 * 0.0025), rel=1e-5)


def test_contact_swing_track_punishes_swing_force_and_stance_motion():
    # left in stance moving at (1, 2) m/s; right in swing carrying (0, 0, 10) N
    x = make(stance=[1.0, 0.0], foot_vel=[[1.0, 2.0, 7.0], [9.0, 9.0, 9.0]],
             foot_force=[[100.0, 0, 0], [0, 0, 10.0]])
    expected = -(1 - math.exp(-100 / 50)) - (1 - math.exp(-5 / 5))
    assert val("contact_swing_track", x) == pytest.approx(expected, rel=1e-5)
    assert val("contact_swing_track", make(stance=[1.0, 1.0])) == 0.0


def test_natural_swing_arm_contralateral_target():
    q = DEFAULT.copy()
    q[6] += 0.2  # right hip pitch +0.2 -> left shoulder pitch target +0.1 (gain 0.5)
    q[17] += 0.1  # left shoulder follows exactly
    q[24] += 0.1  # right shoulder off by 0.1 (left hip at default)
    qd = np.zeros(NJ, np.float32)
    qd[0] = 1.0  # left hip pitch -> right shoulder velocity target 0.5; actual 0
    x = make(joint_pos=q, joint_vel=qd)
    assert val("natural_swing_arm", x) == pytest.approx(math.exp(-0.01 / 0.02) + math.exp(-0.25 / 0.1),
                                                        rel=1e-5)


def test_regularization_terms():
    a, a1, a2 = np.zeros(32), np.zeros(32), np.zeros(32)
    a[0], a1[0], a2[0], a[31] = 1.0, 0.5, 0.5, 0.2  # 1 - 1 + 0.5 = 0.5 ; 0.2
    x = make(action=a, prev_action=a1, prev_prev_action=a2)
    assert val("action_smoothness", x) == pytest.approx(0.25 + 0.04, rel=1e-5)
    assert val("gait_action_limit", make(gait_violation_hz=0.3)) == pytest.approx(0.3)
    qd = np.zeros(NJ)
    qd[:2] = [3.0, -4.0]
    tau = np.zeros(NJ)
    tau[:2] = [10.0, 2.0]
    x = make(joint_vel=qd, torque=tau, prev_torque=np.zeros(NJ), joint_acc=qd * 10)
    assert val("joint_vel_l2", x) == pytest.approx(25.0)
    assert val("joint_acc_l2", x) == pytest.approx(2500.0)
    assert val("joint_torque_l2", x) == pytest.approx(104.0)
    assert val("torque_rate", x) == pytest.approx(104.0)
    assert val("joint_power", x) == pytest.approx(30.0 + 8.0)


def test_limit_terms():
    q = np.zeros(NJ)
    q[0], q[1] = 1.25, -1.5  # 0.25 + 0.5 outside [-1, 1]
    qd = np.zeros(NJ)
    qd[0], qd[1] = 10.5, -15.0  # 0.5 + min(5, 1)
    tau_d = np.zeros(NJ)
    tau_d[0] = 200.0
    tau = np.zeros(NJ)
    tau[0] = 150.0
    x = make(joint_pos=q, joint_vel=qd, torque=tau, torque_desired=tau_d)
    assert val("joint_pos_limits", x) == pytest.approx(0.75)
    assert val("joint_vel_limits", x) == pytest.approx(1.5)
    assert val("joint_torque_limits", x) == pytest.approx(50.0)


def test_joint_deviation_groups():
    q = DEFAULT.copy()
    q[12] += 0.1
    q[16] += 0.2  # waist yaw, head pitch
    q[20] -= 0.3  # left elbow
    q[1] += 0.4
    q[0] += 9.0  # hip roll counts, hip pitch does not
    x = make(joint_pos=q)
    assert val("joint_deviation_waist", x) == pytest.approx(0.05, rel=1e-4)
    assert val("joint_deviation_arm", x) == pytest.approx(0.09, rel=1e-4)
    assert val("joint_deviation_hip", x) == pytest.approx(0.16, rel=1e-4)


def test_base_terms():
    x = make(base_lin_acc=[1.0, 2.0, 2.0], base_ang_vel=[0.3, 0.4, 5.0], projected_gravity=[0.1, 0.2, -0.97])
    assert val("lin_acc_l2", x) == pytest.approx(9.0)
    assert val("ang_vel_xy_l2", x) == pytest.approx(0.25)
    assert val("projected_gravity_l2", x) == pytest.approx(0.05)


def test_foot_terms():
    x = make(
        undesired_contact_count=2.0,
        foot_force=[[30.0, 40.0, 20.0], [10.0, 0.0, 100.0]],  # left stumbles (50 > 40)
        foot_contact=[1.0, 0.0],
        foot_vel=[[0.3, 0.4, 0.0], [5.0, 0.0, 0.0]], foot_ang_vel=[[0.0, 0.0, 2.0], [9.0, 0.0, 0.0]],
    )
    assert val("undesired_contacts", x) == 2.0
    assert val("feet_stumble", x) == 1.0
    assert val("feet_slide", x) == pytest.approx(0.5 + 0.25 * 2.0)


def test_foot_clearance_punishes_a_low_foot_that_moves_forward():
    # left: 0.15 m/s (half of v_ref 0.3) at 4 cm (0.6 of h_c 0.1 m short) -> 0.5 * 0.36; right: 1 m/s at
    # 12 cm (higher than h_c) -> 0
    x = make(command=[0.5, 0, 0], foot_vel=[[0.09, 0.12, -1.0], [1.0, 0.0, 0.0]], foot_height_m=[0.04, 0.12])
    assert val("foot_clearance", x) == pytest.approx(0.5 * 0.36, rel=1e-5)
    # a planted foot (no horizontal speed) at 0 m is not punished; one dragged at 1 m/s on the ground is (1)
    x = make(command=[0.5, 0, 0], foot_vel=[[0.0, 0.0, 0.3], [1.0, 0.0, 0.0]], foot_height_m=[0.0, 0.0])
    assert val("foot_clearance", x) == pytest.approx(1.0)
    x = make(command=[0.05, 0, 0], foot_vel=[[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]], foot_height_m=[0.0, 0.0])
    assert val("foot_clearance", x) == 0.0  # stand command


def test_feet_air_time_biped():
    # right in the air for 0.3 s, left on the ground for 0.2 s: min = 0.2
    x = make(command=[0.5, 0, 0], foot_contact=[1.0, 0.0], foot_contact_time_s=[0.2, 0.0],
             foot_air_time_s=[0.0, 0.3])
    assert val("feet_air_time", x) == pytest.approx(0.2)
    x = make(command=[0.5, 0, 0], foot_contact=[1.0, 0.0], foot_contact_time_s=[0.9, 0.0],
             foot_air_time_s=[0.0, 0.7])
    assert val("feet_air_time", x) == pytest.approx(0.5)  # cap
    x = make(command=[0.5, 0, 0], foot_contact=[1.0, 1.0], foot_contact_time_s=[0.9, 0.6])
    assert val("feet_air_time", x) == 0.0  # double stance
    x = make(command=[0.05, 0, 0], foot_contact=[1.0, 0.0], foot_contact_time_s=[0.2, 0.0],
             foot_air_time_s=[0.0, 0.3])
    assert val("feet_air_time", x) == 0.0  # standing command


def test_feet_hold_and_stair_flat():
    x = make(stance=[1.0, 1.0], foot_contact=[1.0, 0.0], hold_dist_sq_m2=[0.01, 0.0],
             sole_unevenness_m=[0.1, 0.0])
    assert val("feet_hold", x) == pytest.approx(math.exp(-1.0), rel=1e-5)  # right not in contact
    assert val("feet_stair_flat", x) == pytest.approx(math.exp(-0.4), rel=1e-5)


def test_compute_rewards_total_and_key_check():
    x = make(command=[1.0, 0.0, 0.0])
    scales = R.default_scales()
    total, contributions, raw = R.compute_rewards(x, PARAMS, scales)
    assert set(raw) == set(R.REWARD_TERMS) and list(contributions) == list(R.REWARD_TERMS)
    assert float(total) == pytest.approx(sum(scales[k] * float(v) for k, v in raw.items()), rel=1e-5)
    with pytest.raises(KeyError, match="missing"):
        R.compute_rewards(x, PARAMS, {k: v for k, v in scales.items() if k != "feet_hold"})


def test_compute_rewards_dt_factor_scales_all_and_penalty_scale_only_negative_terms():
    """tracking_lin_vel (+1.0) = 1 at a perfectly tracked command; joint_vel_l2 (-1e-3) = |qd|^2 = 4 * 31."""
    x = make(command=[0.0, 0.0, 0.0], joint_vel=np.full(31, 2.0))
    scales = {k: 0.0 for k in R.REWARD_TERMS} | {"tracking_lin_vel": 1.0, "joint_vel_l2": -1e-3}
    total, contributions, raw = R.compute_rewards(x, PARAMS, scales, dt_factor=0.02, penalty_scale=0.25)
    assert float(raw["joint_vel_l2"]) == pytest.approx(124.0)
    assert float(contributions["tracking_lin_vel"]) == pytest.approx(1.0 * 1.0 * 0.02, rel=1e-6)
    assert float(contributions["joint_vel_l2"]) == pytest.approx(-1e-3 * 124.0 * 0.02 * 0.25, rel=1e-6)
    assert float(total) == pytest.approx(0.02 - 0.00062, rel=1e-5)


def test_paper_weights_signs():
    s = R.default_scales()
    assert s["tracking_lin_vel"] == 1.0 and s["joint_pos_limits"] == -0.2 and s["gait_action_limit"] == -0.25
    assert s["joint_deviation_hip"] == -0.5 and s["feet_stair_flat"] == 0.25 and s[
        "undesired_contacts"] == -1.5
    assert len(R.PAPER_TERMS) == 27 and all(s[n] == 0.0 for n in set(s) - set(R.PAPER_TERMS))


def test_penalty_curriculum_scale_by_hand():
    f = R.penalty_curriculum_scale
    assert float(f(0, 0.1, 100)) == pytest.approx(0.1)
    assert float(f(50, 0.1, 100)) == pytest.approx(0.1 + 0.9 * 0.5)   # 0.55
    assert float(f(100, 0.1, 100)) == pytest.approx(1.0)
    assert float(f(5000, 0.1, 100)) == pytest.approx(1.0)
    # ramp 0: the paper's weights throughout
    assert float(f(0, 0.1, 0)) == 1.0
    assert float(jax.jit(lambda k: f(k, 0.2, 10))(jnp.int32(5))) == pytest.approx(0.6)


def test_yaw_error_mean_steps_an_ema_by_hand():
    from gaphl.sim.measure import yaw_error_mean

    assert float(yaw_error_mean(0.0, 0.5, 0.02, 1.0)) == pytest.approx(0.01)       # dt / tau = 0.02
    assert float(yaw_error_mean(0.1, -0.1, 0.02, 0.1)) == pytest.approx(0.1 - 0.2 * 0.2)
    assert float(yaw_error_mean(0.1, -0.3, 0.02, 0.01)) == pytest.approx(-0.3)     # dt / tau capped at 1
    assert float(yaw_error_mean(0.1, -0.3, 0.02, 0.0)) == pytest.approx(-0.3)      # no filter
