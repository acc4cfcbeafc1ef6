"""The success criterion on hand-made trajectories, and confidence intervals on known counts."""

import jax.numpy as jnp
import numpy as np
import pytest

from gaphl.evaluation import protocol
from gaphl.evaluation import rollout as er
from gaphl.rl import recipes

J = 3
RANGE = np.array([[-1.0, 1.0]] * J)
TAU_LIMIT = np.array([50.0] * J)


def _traj(t=100, speed_m_per_step=0.02):
    """A clean walk along +x: 0.02 m per 20 ms step = 1 m/s, upright, 0.9 m above the terrain."""
    x = np.arange(t) * speed_m_per_step
    return dict(
        base_pos_m=np.stack([x, np.zeros(t), np.full(t, 0.9)], -1)[None],
        base_height_above_terrain_m=np.full((1, t), 0.9),
        projected_gravity=np.tile([0.0, 0.0, -1.0], (1, t, 1)),
        body_clearance_m=np.full((1, t), 0.3),
        joint_pos_rad=np.zeros((1, t, J)),
        joint_range_rad=RANGE,
        demanded_torque_nm=np.zeros((1, t, J)),
        torque_limit_nm=TAU_LIMIT,
        direction_xy=np.array([1.0, 0.0]),
    )


def _judge(traj, **kw):
    return protocol.judge_rollouts(**traj, criteria=protocol.SuccessCriteria(distance_m=1.0, **kw))


def test_clean_pass_reaches_goal_at_the_right_step():
    out = _judge(_traj())
    assert out["success"][0] and out["reason"][0] == protocol.SUCCESS
    assert out["steps_to_goal"][0] == 50  # 50 * 0.02 m = 1.0 m


def test_backward_walk_counts_distance_along_the_command():
    tr = _traj()
    tr["base_pos_m"] = tr["base_pos_m"] * np.array([-1.0, 1.0, 1.0])
    assert not _judge(tr)["success"][0]  # walking backward with a forward command
    tr["direction_xy"] = np.array([-1.0, 0.0])
    assert _judge(tr)["success"][0]


def test_fall_before_goal_fails_with_reason_fall():
    tr = _traj()
    tr["base_height_above_terrain_m"][0, 30:] = 0.3
    out = _judge(tr)
    assert not out["success"][0] and out["reason"][0] == protocol.FALL
    assert out["distance_m"][0] == pytest.approx(30 * 0.02)


def test_tilt_is_a_fall():
    tr = _traj()
    angle = 1.2  # rad > 1.0
    tr["projected_gravity"][0, 20:] = [np.sin(angle), 0.0, -np.cos(angle)]
    assert _judge(tr)["reason"][0] == protocol.FALL


def test_knee_hitting_a_step_is_body_contact():
    tr = _traj()
    tr["body_clearance_m"][0, 25] = -0.01  # knee 1 cm into a stair nosing for one step
    out = _judge(tr)
    assert out["reason"][0] == protocol.BODY_CONTACT and not out["success"][0]


def test_events_after_the_goal_do_not_count():
    tr = _traj()
    tr["base_height_above_terrain_m"][0, 60:] = 0.1  # falls after reaching 1 m at step 50
    assert _judge(tr)["success"][0]


def test_joint_limit_margin():
    tr = _traj()
    tr["joint_pos_rad"][0, 10, 1] = 1.04  # within the 0.05 margin
    assert _judge(tr)["success"][0]
    tr["joint_pos_rad"][0, 10, 1] = 1.06
    out = _judge(tr)
    assert out["reason"][0] == protocol.JOINT_LIMIT and out["joint_limit_joint"][0] == 1
    assert out["joint_limit_side"][0] == 1  # 1.06 > 1.0 + 0.05: past the upper stop
    tr["joint_pos_rad"][0, 10, 0] = -9.0  # two joints out at the failing step: the lower index is named
    out = _judge(tr)
    assert out["joint_limit_joint"][0] == 0 and out["joint_limit_side"][0] == -1  # -9 is below its range
    assert _judge(_traj())["joint_limit_joint"][0] == -1  # a success names none
    assert _judge(_traj())["joint_limit_side"][0] == 0


def test_joint_limit_counts_name_the_joints_most_first():
    from gaphl.evaluation import rollout as er
    from gaphl.sim.robot import constants as rc

    counts = er.joint_limit_counts(np.array([-1, 3, 0, 3, -1, 3, 0, 7]))
    assert counts == {rc.JOINT_NAMES[3]: 3, rc.JOINT_NAMES[0]: 2, rc.JOINT_NAMES[7]: 1}
    assert list(counts) == [rc.JOINT_NAMES[3], rc.JOINT_NAMES[0], rc.JOINT_NAMES[7]]
    assert er.joint_limit_counts(np.array([-1, -1])) == {}
    sided = er.joint_limit_counts(np.array([3, 3, 3, -1]), np.array([1, -1, 1, 0]))  # the stop is named
    assert sided == {rc.JOINT_NAMES[3] + ">hi": 2, rc.JOINT_NAMES[3] + "<lo": 1}


def test_sustained_torque_saturation_only():
    tr = _traj()
    tr["demanded_torque_nm"][0, 10:35, 0] = 60.0  # 25 steps = 0.5 s: allowed (not more than 0.5 s)
    assert _judge(tr)["success"][0]
    tr["demanded_torque_nm"][0, 10:36, 0] = 60.0  # 26 steps: violation at step 35
    out = _judge(tr)
    assert out["reason"][0] == protocol.TORQUE_LIMIT
    assert out["torque_limit_joint"][0] == 0 and out["joint_limit_joint"][0] == -1


def test_torque_failure_names_the_joint_saturated_longest_in_the_failing_run():
    tr = _traj()
    tr["demanded_torque_nm"][0, 10:36, 2] = -60.0  # joint 2 saturated for 26 steps: the failure, at step 35
    tr["demanded_torque_nm"][0, 30:36, 1] = 55.0  # joint 1 only for the last 6 of them
    tr["demanded_torque_nm"][0, 0:9, 0] = 70.0  # joint 0 before the run (outside its 26-step window)
    out = _judge(tr)
    assert out["reason"][0] == protocol.TORQUE_LIMIT and out["torque_limit_joint"][0] == 2
    assert out["distance_m"][0] == pytest.approx(35 * 0.02)
    assert _judge(_traj())["torque_limit_joint"][0] == -1  # a success names none


def test_timeout_when_too_slow():
    out = _judge(_traj(speed_m_per_step=0.005))
    assert out["reason"][0] == protocol.TIMEOUT and out["distance_m"][0] == pytest.approx(99 * 0.005)


def test_longest_run():
    m = np.array([[1, 1, 0, 1, 1, 1, 0], [0, 0, 0, 0, 0, 0, 0]], dtype=bool)
    assert protocol.longest_run(m).tolist() == [3, 0]


@pytest.mark.parametrize(
    "k,n,low,high",
    [(8, 10, 0.4902, 0.9433), (0, 10, 0.0, 0.2775), (10, 10, 0.7225, 1.0), (128, 256, 0.4392, 0.5608)],
)
def test_wilson_interval_known_counts(k, n, low, high):
    lo, hi = protocol.wilson_interval(k, n)
    assert lo == pytest.approx(low, abs=1e-4) and hi == pytest.approx(high, abs=1e-4)


def test_summarize_counts_reasons():
    s = protocol.summarize(np.array([True, False, False, True]), np.array([0, 1, 5, 0]))
    assert s["n"] == 4 and s["successes"] == 2 and s["ratio"] == 0.5
    assert s["reasons"]["fall"] == 1 and s["reasons"]["timeout"] == 1 and s["reasons"]["success"] == 2


def test_env_termination_is_a_fall_and_distance_is_taken_before_the_reset():
    tr = _traj()
    terminated = np.zeros((1, 100), dtype=bool)
    terminated[0, 40] = True
    tr["base_pos_m"][0, 40:, 0] = 0.0  # auto-reset puts the robot back at the start
    out = protocol.judge_rollouts(**tr, criteria=protocol.SuccessCriteria(distance_m=1.0),
                                  terminated=terminated)
    assert out["reason"][0] == protocol.FALL
    assert out["distance_m"][0] == pytest.approx(39 * 0.02)


def test_body_contact_says_the_part_and_whether_the_robot_walked_on():
    """Three rollouts (1 m/s, goal 1.0 m at step 50): a shin graze at step 20 that it walks through, an arm
    contact at step 20 followed by a fall at step 30, and a shin contact at step 45 with the fall at step 50,
    the goal's step (safety first: not walked on)."""
    tr = {k: (np.repeat(v, 3, axis=0) if k not in ("joint_range_rad", "torque_limit_nm", "direction_xy")
              else v) for k, v in _traj().items()}
    leg = np.zeros((3, 100), bool)
    tr["body_clearance_m"][0, 20] = -1.0
    leg[0, 20] = True
    tr["body_clearance_m"][1, 20:25] = -0.01
    tr["base_height_above_terrain_m"][1, 30:] = 0.3
    tr["body_clearance_m"][2, 45] = -1.0
    leg[2, 45] = True
    tr["base_height_above_terrain_m"][2, 50:] = 0.3
    out = protocol.judge_rollouts(**tr, criteria=protocol.SuccessCriteria(distance_m=1.0), leg_contact=leg)
    assert list(out["reason"]) == [protocol.BODY_CONTACT] * 3
    assert list(out["contact_part"]) == [1, 2, 1]
    assert list(out["walked_on"]) == [True, False, False]
    assert protocol.contact_part_counts(out["contact_part"]) == {"leg": 2, "upper_body": 1}
    clean = _judge(_traj())
    assert clean["contact_part"][0] == 0 and not clean["walked_on"][0]
    cell = dict(scenario="s1", method="sts", mode="height_noisy", successes=0, n=3, ratio=0.0, ci_low=0.0,
                ci_high=0.5, reasons={**{n: 0 for n in protocol.REASON_NAMES.values()}, "body_contact": 3},
                mean_distance_m=0.5, body_contact_parts={"leg": 2, "upper_body": 1}, body_contact_walked_on=1)
    md = protocol.success_table_markdown([cell], {}, "cpu", "native")
    assert "| s1 | sts | height_noisy | 3 | 2 | 1 | 1 |" in md
    assert "body contact {'leg': 2, 'upper_body': 1}, 1 walked on" in protocol.cell_line(cell)


def test_an_env_termination_for_a_judged_cause_is_that_cause_not_a_fall():
    """The env ends the episode at step 40 past a stop (rollout 0: joint 1 was 0.03 rad past its upper stop
    at step 39, the record at 40 shows the reset robot) or at a leg contact (rollout 1); rollout 2 is a
    termination without such a cause: a fall, as before."""
    tr = {k: (np.repeat(v, 3, axis=0) if k not in ("joint_range_rad", "torque_limit_nm", "direction_xy")
              else v) for k, v in _traj().items()}
    terminated = np.zeros((3, 100), bool)
    terminated[:, 40] = True
    tr["joint_pos_rad"][0, 39, 1] = 1.03
    past, leg = np.zeros((3, 100), bool), np.zeros((3, 100), bool)
    past[0, 40] = True
    leg[1, 40] = True
    tr["body_clearance_m"][1, 40] = -1.0
    explained = terminated & (past | leg)
    out = protocol.judge_rollouts(**tr, criteria=protocol.SuccessCriteria(distance_m=1.0),
                                  terminated=terminated, leg_contact=leg, past_stop=past, explained=explained)
    assert list(out["reason"]) == [protocol.JOINT_LIMIT, protocol.BODY_CONTACT, protocol.FALL]
    assert out["joint_limit_joint"][0] == 1 and out["joint_limit_side"][0] == 1
    assert list(out["contact_part"]) == [0, 1, 0] and not out["walked_on"].any()
    np.testing.assert_allclose(out["distance_m"], 39 * 0.02)


def test_success_table_lists_every_cell():
    cells = [dict(scenario="s1", method=m, mode="height_noisy", successes=k, n=4, ratio=k / 4, ci_low=0.1,
                  ci_high=0.9, reasons={n: 0 for n in protocol.REASON_NAMES.values()}, mean_distance_m=1.0)
             for m, k in (("sts", 3), ("cts", 1))]
    md = protocol.success_table_markdown(cells, {"sts": {"iteration": 5}}, "cpu", "native")
    assert "3/4 = 0.75" in md and "1/4 = 0.25" in md and "| s1 |" in md
    assert "Device: cpu, physics: native." in md


def test_success_table_names_the_failing_joints():
    reasons = {n: 0 for n in protocol.REASON_NAMES.values()}
    cell = dict(scenario="stairs10_forward_0.5", method="sts_teacher", mode="height_gt", successes=97, n=128,
                ratio=97 / 128, ci_low=0.7, ci_high=0.8,
                reasons={**reasons, "joint_limit": 2, "torque_limit": 29},
                mean_distance_m=2.7, joint_limit_joints={"right_ankle_pitch>hi": 2},
                torque_limit_joints={"right_ankle_pitch": 28, "left_ankle_pitch": 1})
    md = protocol.success_table_markdown([cell], {}, "cpu", "native")
    assert ("| stairs10_forward_0.5 | sts_teacher | height_gt | 2 | right_ankle_pitch>hi 2 | 29 | "
            "right_ankle_pitch 28, left_ankle_pitch 1 |") in md
    clean = dict(cell, reasons=reasons, joint_limit_joints={}, torque_limit_joints={})
    assert "by joint" not in protocol.success_table_markdown([clean], {}, "cpu", "native")


def test_gait_trace_title_says_what_the_trace_covers():
    series = {"time_s": [0.0, 0.5], "base_x_m": [0.0, 0.25], "command_yaw_rad_s": [0.0, 0.0], "method": "sts"}
    assert protocol.gait_trace_title(series) == (
        "gait trace (sts): 1 s, 0.2 m along the flat -> stairs up -> turn -> stairs down course, no turn "
        "commanded yet")
    assert " 0.0 m " in protocol.gait_trace_title({**series, "base_x_m": [0.0, -0.004]})  # not "-0.0 m"
    series["command_yaw_rad_s"] = [0.0, 0.5]
    assert protocol.gait_trace_title(series).endswith("course")


def test_terrain_level_plot_says_so_when_empty(tmp_path):
    assert protocol.plot_terrain_levels(tmp_path, tmp_path / "levels.png") is False
    assert (tmp_path / "levels.png").stat().st_size > 0


def test_scenario_named_registered_and_ladder_cells():
    assert protocol.scenario_named("stairs20_forward_0.5") is protocol.PAPER_SCENARIOS[1]
    s = protocol.scenario_named("stairs10_forward_0.5")
    assert (s.terrain, s.step_height_m, s.command_vx_m_s, s.distance_m) == ("stairs", 0.10, 0.5, 3.0)
    s = protocol.scenario_named("stairs7_backward_0.3")
    assert (s.step_height_m, s.command_vx_m_s) == (0.07, -0.3)
    s = protocol.scenario_named("gap25_forward_0.5")
    assert (s.terrain, s.gap_width_m, s.command_vx_m_s) == ("gap", 0.25, 0.5)
    for bad in ("gap25_backward_0.5", "stairs0_forward_0.5", "stairs10_forward_0", "stairs10_up_0.5", "walk"):
        assert protocol.scenario_named(bad) is None, bad


def test_the_judged_env_keeps_the_training_mdp_but_not_the_terminations_the_judge_counts_itself():
    trained = recipes.get("walk_terrain_v8_leg_torque_noclock").env
    assert trained.terminate_leg_contact and trained.terminate_past_joint_stop
    judged = er.policy_env_config({"env_config": recipes.env_config_to_dict(trained)})
    assert not judged.terminate_leg_contact and not judged.terminate_past_joint_stop
    assert not judged.curriculum_enabled
    assert judged.reward_scales == trained.reward_scales
    assert judged.joint_limit_timeconst_s == trained.joint_limit_timeconst_s == 0.01


def test_held_heading_is_trainings_heading_controller_toward_the_spawn_heading():
    cfg = recipes.get("walk_terrain_v8_leg_torque_noclock").env
    yaw = jnp.array([0.3, -0.1, 2.0, 0.3])  # base headings (rad); quaternions about z
    quat = jnp.stack([jnp.cos(yaw / 2), 0 * yaw, 0 * yaw, jnp.sin(yaw / 2)], axis=-1)
    spawn = jnp.array([0.0, 0.0, 0.0, 0.5])
    command = jnp.array([[0.5, 0.0, 0.2], [0.5, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(er.held_heading(command, quat, spawn, cfg, 0.0), command)  # off
    held = np.asarray(er.held_heading(command, quat, spawn, cfg, 0.5))
    assert cfg.command_yaw_rad_s == (-1.0, 1.0)
    np.testing.assert_allclose(held[:, :2], command[:, :2])
    # 0.5 /s x (spawn - yaw); 0.5 x -2.0 clipped at the yaw range; a stand command stays zero
    np.testing.assert_allclose(held[:, 2], [-0.15, 0.05, -1.0, 0.0], atol=1e-6)
