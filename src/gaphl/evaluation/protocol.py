"""Success-ratio evaluation: scenarios, the success criterion, confidence intervals.

The paper (Sec. IV-C) defines the success ratio as "the fraction of rollouts in which the robot travels a
fixed distance without falling or violating safety constraints". We make that precise:

A rollout **succeeds** when its base has travelled ``distance_m`` along the commanded direction (measured
from its start, in the world frame) before the time limit, and at no control step before that:

* ``fall``: the base is lower than ``min_base_height_m`` above the terrain under it, or its tilt (angle
  between the base z-axis and world up, from the projected gravity) exceeds ``max_tilt_rad``;
* ``body_contact``: a thigh or shin (knee included) touches the terrain — on stairs "a knee hitting a
  step" — or a torso, head or arm geom's bounding sphere is within ``contact_margin_m`` of the terrain
  surface under it; the judge says which (``contact_part``: leg or upper body) and whether the rollout
  reached the goal afterwards without a fall (``walked_on``), so a report can tell a graze from a crash;
* ``joint_limit``: a joint position leaves its range by more than ``joint_limit_margin_rad`` (the hard stop);
* ``torque_limit``: the PD law demanded more than the torque limit on some joint for more than
  ``max_torque_saturation_s`` in a row (brief saturation is normal, sustained saturation is not).

Rollouts that neither fail nor reach the distance in time are ``timeout`` failures. The reason codes let the
report say *why* a method fails.

All functions here are numpy, batched over rollouts: trajectories are recorded by the JAX rollout in the
eval stage and judged here, so the criterion is testable on hand-made trajectories.
"""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import numpy as np

from gaphl.core.fileio import save_figure_atomic, write_json_atomic
from gaphl.core.stage_io import say_if_empty
from gaphl.sim import terminations

# Reason codes (first failure wins; ``SUCCESS`` = 0).
SUCCESS = 0
FALL = 1
BODY_CONTACT = 2
JOINT_LIMIT = 3
TORQUE_LIMIT = 4
TIMEOUT = 5
REASON_NAMES = {
    SUCCESS: "success",
    FALL: "fall",
    BODY_CONTACT: "body_contact",
    JOINT_LIMIT: "joint_limit",
    TORQUE_LIMIT: "torque_limit",
    TIMEOUT: "timeout",
}


@dataclasses.dataclass(frozen=True)
class SuccessCriteria:
    """Thresholds of the success criterion (see module docstring)."""

    distance_m: float = 3.0
    """Distance to travel along the commanded direction to succeed."""
    min_base_height_m: float = terminations.FALL_MIN_BASE_HEIGHT_M
    """Fall if the base is lower than this above the terrain under it (standing: about 0.9 m)."""
    max_tilt_rad: float = terminations.FALL_MAX_TILT_RAD
    """Fall if the base z-axis is tilted more than this from vertical (57 deg)."""
    contact_margin_m: float = 0.0
    """Body contact if a non-foot body point is closer than this to the terrain surface
    (<= 0: penetration)."""
    joint_limit_margin_rad: float = terminations.JOINT_STOP_MARGIN_RAD
    """Joint-limit violation if a joint leaves its range by more than this."""
    max_torque_saturation_s: float = terminations.TORQUE_SATURATION_MAX_S
    """Torque-limit violation if some joint's demanded torque exceeds its limit longer than this."""
    ctrl_dt_s: float = 0.02
    """Control period of the recorded trajectory."""


@dataclasses.dataclass(frozen=True)
class Scenario:
    """One evaluation cell: a scripted terrain, a constant command, a start offset range."""

    name: str
    terrain: str
    """``stairs`` | ``gap`` | ``side_stairs`` | ``flat``."""
    step_height_m: float = 0.0
    gap_width_m: float = 0.0
    command_vx_m_s: float = 0.0
    command_vy_m_s: float = 0.0
    distance_m: float = 3.0
    duration_s: float = 12.0
    start_offset_m: float = 0.3
    """Start positions are drawn uniformly within +/- this along the direction of travel (and laterally)."""


# Walking on flat ground, judged like the climbing cells (80 % of the commanded distance in 12 s).
FLAT_SCENARIOS: tuple[Scenario, ...] = (
    Scenario("flat_forward_0.5", "flat", command_vx_m_s=0.5, distance_m=4.8),
    Scenario("flat_forward_1.0", "flat", command_vx_m_s=1.0, distance_m=9.6),
)
# The paper's four cells, then cells beyond the paper (a wider gap, sideways stairs).
PAPER_SCENARIOS: tuple[Scenario, ...] = (
    Scenario("stairs15_backward_0.5", "stairs", step_height_m=0.15, command_vx_m_s=-0.5),
    Scenario("stairs20_forward_0.5", "stairs", step_height_m=0.20, command_vx_m_s=0.5),
    Scenario("stairs20_forward_0.8", "stairs", step_height_m=0.20, command_vx_m_s=0.8),
    Scenario("gap40_forward_0.5", "gap", gap_width_m=0.40, command_vx_m_s=0.5),
)
EXTRA_SCENARIOS: tuple[Scenario, ...] = (
    Scenario("gap46_forward_0.5", "gap", gap_width_m=0.46, command_vx_m_s=0.5),
    Scenario("side_stairs15_lateral_0.3", "side_stairs", step_height_m=0.15, command_vy_m_s=0.3,
             distance_m=1.5),
)


NAMED_SCENARIOS: tuple[Scenario, ...] = FLAT_SCENARIOS + PAPER_SCENARIOS + EXTRA_SCENARIOS
_LADDER_NAME = re.compile(r"(stairs|gap)([1-9][0-9]?)_(forward|backward)_([0-9]+(?:\.[0-9]+)?)")


def scenario_named(name: str) -> Scenario | None:
    """A registered cell by name, else a ladder cell parsed from ``stairs<H cm>_<forward|backward>_<v m/s>``
    or ``gap<W cm>_forward_<v m/s>`` (the paper's cells' geometry and judging at another riser height or gap
    width: how far below the paper's cell a policy stands), else None. A parsed name that is also registered
    gives the registered cell."""
    for s in NAMED_SCENARIOS:
        if s.name == name:
            return s
    match = _LADDER_NAME.fullmatch(name)
    if match is None:
        return None
    kind, direction = match.group(1), match.group(3)
    size_cm, speed = int(match.group(2)), float(match.group(4))
    if speed <= 0 or (kind == "gap" and direction == "backward"):
        return None
    vx = speed if direction == "forward" else -speed
    if kind == "stairs":
        return Scenario(name, "stairs", step_height_m=size_cm / 100, command_vx_m_s=vx)
    return Scenario(name, "gap", gap_width_m=size_cm / 100, command_vx_m_s=vx)


def longest_run(mask: np.ndarray) -> np.ndarray:
    """Length of the longest run of True along axis 1. mask [B, T] -> [B] (int)."""
    mask = np.asarray(mask, dtype=bool)
    b, t = mask.shape
    run = np.zeros(b, dtype=np.int64)
    best = np.zeros(b, dtype=np.int64)
    for i in range(t):
        run = np.where(mask[:, i], run + 1, 0)
        best = np.maximum(best, run)
    return best


def judge_rollouts(
    *,
    base_pos_m: np.ndarray,
    base_height_above_terrain_m: np.ndarray,
    projected_gravity: np.ndarray,
    body_clearance_m: np.ndarray,
    joint_pos_rad: np.ndarray,
    joint_range_rad: np.ndarray,
    demanded_torque_nm: np.ndarray,
    torque_limit_nm: np.ndarray,
    direction_xy: np.ndarray,
    criteria: SuccessCriteria,
    terminated: np.ndarray | None = None,
    leg_contact: np.ndarray | None = None,
    past_stop: np.ndarray | None = None,
    explained: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Judge B recorded rollouts of T control steps.

    Args:
      base_pos_m: [B, T, 3] world base position.
      base_height_above_terrain_m: [B, T] base z minus terrain height under the base.
      projected_gravity: [B, T, 3] gravity in the base frame (unit).
      body_clearance_m: [B, T] smallest height of any non-foot/shin body point above the terrain under it
        (the env measures it: ``gaphl.sim.env.body_clearance_m(state.metrics)``).
      joint_pos_rad: [B, T, J]; joint_range_rad: [J, 2].
      demanded_torque_nm: [B, T, J] unclipped PD torque; torque_limit_nm: [J].
      direction_xy: [B, 2] or [2], unit direction of travel (the command's direction).
      criteria: thresholds.
      terminated: [B, T] bool, optional: the env ended the episode at this step (its own fall / torso-contact
        checks). Counted as ``FALL``; the env auto-resets then, so the distance is taken one step earlier.
      leg_contact: [B, T] bool, optional: a thigh/shin touched the terrain at this step (part of
        ``body_clearance_m``'s contact); it names the part of a body-contact failure.
      past_stop: [B, T] bool, optional: the env measured a joint more than the margin past its stop at this
        step (its terminal step's metrics survive its auto-reset; ``joint_pos_rad`` there is the reset robot).
      explained: [B, T] bool, optional: the env's termination at this step had a cause judged here (a stop
        passed, a leg contact): not a fall; that cause's own check fails the rollout.

    Returns dict with ``success`` [B] bool, ``reason`` [B] int (REASON_NAMES), ``distance_m`` [B] (progress
    along the direction at the end or at the first failure), ``steps_to_goal`` [B] (-1 if never reached),
    ``joint_limit_joint`` [B] (for a JOINT_LIMIT failure the first joint index out of its range then, else
    -1), ``joint_limit_side`` [B] (+1: that joint passed its upper stop, -1: its lower, 0: no such failure),
    ``torque_limit_joint`` [B] (for a TORQUE_LIMIT failure the joint saturated longest in the run that
    failed it, else -1) and :func:`contact_detail`'s ``contact_part`` [B] and ``walked_on`` [B].
    """
    base_pos_m = np.asarray(base_pos_m, dtype=np.float64)
    b, t, _ = base_pos_m.shape
    direction = np.broadcast_to(np.asarray(direction_xy, dtype=np.float64), (b, 2))
    direction = direction / np.maximum(np.linalg.norm(direction, axis=-1, keepdims=True), 1e-9)
    progress = np.einsum("btk,bk->bt", base_pos_m[..., :2] - base_pos_m[:, :1, :2], direction)

    gravity = np.asarray(projected_gravity, dtype=np.float64)
    # recorded in float32
    gravity = gravity / np.maximum(np.linalg.norm(gravity, axis=-1, keepdims=True), 1e-9)
    fall = terminations.fallen(np.asarray(base_height_above_terrain_m), gravity, criteria.min_base_height_m,
                               criteria.max_tilt_rad)
    ended, explained = (np.zeros_like(fall) if x is None else np.asarray(x, bool)
                        for x in (terminated, explained))
    fall = fall | (ended & ~explained)
    contact = np.asarray(body_clearance_m) < criteria.contact_margin_m
    q = np.asarray(joint_pos_rad)
    hi = np.asarray(joint_range_rad)[:, 1]
    overshoot = terminations.joint_stop_overshoot(q, np.asarray(joint_range_rad))  # [B, T, J] rad
    out_of_range = overshoot > criteria.joint_limit_margin_rad
    joint_violation = out_of_range.any(axis=-1)
    if past_stop is not None:
        joint_violation = joint_violation | np.asarray(past_stop, bool)
    saturated = np.abs(np.asarray(demanded_torque_nm)) > np.asarray(torque_limit_nm)  # [B, T, J]
    max_run = terminations.torque_saturation_max_steps(criteria.ctrl_dt_s, criteria.max_torque_saturation_s)
    torque_violation = saturation_too_long(saturated.any(axis=-1), max_run)

    reached = progress >= criteria.distance_m
    events = np.stack([reached, fall, contact, joint_violation, torque_violation], axis=-1)  # [B, T, 5]
    any_event = events.any(axis=-1)
    first = np.where(any_event.any(axis=1), any_event.argmax(axis=1), t)  # [B]
    end = np.minimum(first, t - 1)
    # the failures at the first event (one on the same step as reaching the goal fails it: safety first)
    fail = events[np.arange(b), end, 1:]  # [B, 4]
    fail_codes = np.array([FALL, BODY_CONTACT, JOINT_LIMIT, TORQUE_LIMIT])[fail.argmax(axis=-1)]
    reason = np.where(first >= t, TIMEOUT, np.where(fail.any(axis=-1), fail_codes, SUCCESS)).astype(np.int64)
    steps_to_goal = np.where(reason == SUCCESS, first, -1).astype(np.int64)
    # which joint left its range (the lowest index among those out at the failing step; at an env's stop
    # termination, whose record is the reset robot, the joint farthest past a stop the step before, -1 if
    # none was yet): the "why" of a joint-limit failure, -1 for every other outcome
    limit_joint, at_step = _failing_joint(out_of_range, overshoot, end)
    limit_joint = np.where(reason == JOINT_LIMIT, limit_joint, -1)
    # and which stop it passed: +1 the upper (q > hi + margin), -1 the lower, 0 for every other outcome
    j = np.maximum(limit_joint, 0)
    limit_side = np.where(limit_joint < 0, 0, np.where(q[np.arange(b), at_step, j] > hi[j], 1, -1))
    torque_joint = np.where(reason == TORQUE_LIMIT, _saturating_joint(saturated, end, max_run), -1)
    if terminated is not None:  # the step of an env termination already shows the reset robot
        end = np.where((reason != SUCCESS) & (reason != TIMEOUT), np.maximum(end - 1, 0), end)
    distance = progress[np.arange(b), end]
    return {"success": reason == SUCCESS, "reason": reason, "distance_m": distance,
            "steps_to_goal": steps_to_goal, "joint_limit_joint": limit_joint, "joint_limit_side": limit_side,
            "torque_limit_joint": torque_joint,
            **contact_detail(reason, first, reached, fall | ended, leg_contact)}


def saturation_too_long(saturated: np.ndarray, max_run_steps: int) -> np.ndarray:
    """[B, T]: the saturation run of ``saturated`` [B, T] ending at each step is longer than allowed."""
    run = np.zeros(saturated.shape[0], dtype=np.int64)
    too_long = np.zeros(saturated.shape, dtype=bool)
    for i in range(saturated.shape[1]):
        run = terminations.saturation_run(run, saturated[:, i])
        too_long[:, i] = run > max_run_steps
    return too_long


def _saturating_joint(saturated: np.ndarray, end: np.ndarray, max_run_steps: int) -> np.ndarray:
    """[B]: the joint of ``saturated`` [B, T, J] saturated on the most of the ``max_run_steps + 1`` steps up
    to and including ``end`` [B] (the run that made a torque-limit failure); ties go to the lowest index."""
    counts = np.concatenate([np.zeros_like(saturated[:, :1], dtype=np.int64),
                             np.cumsum(saturated, axis=1, dtype=np.int64)], axis=1)  # [B, T + 1, J]
    rows = np.arange(end.shape[0])
    window = counts[rows, end + 1] - counts[rows, np.maximum(end - max_run_steps, 0)]
    return window.argmax(axis=-1)


def _failing_joint(out_of_range: np.ndarray, overshoot: np.ndarray,
                   end: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(the joint of a joint-limit failure [B], the step it is read at [B]): the lowest joint out of range at
    ``end``; where none is (an env's stop termination: the record shows the reset robot), the joint farthest
    past a stop at ``end - 1``, or -1."""
    rows = np.arange(end.shape[0])
    now = out_of_range[rows, end]
    before = overshoot[rows, np.maximum(end - 1, 0)]
    joint = np.where(now.any(-1), now.argmax(-1), np.where(before.max(-1) > 0, before.argmax(-1), -1))
    return joint, np.where(now.any(-1), end, np.maximum(end - 1, 0))


CONTACT_PARTS = {0: "", 1: "leg", 2: "upper_body"}
"""``contact_part`` codes: 0 no body-contact failure, 1 a thigh/shin, 2 a torso/head/arm geom (or the part
was not recorded)."""


def contact_detail(reason: np.ndarray, first: np.ndarray, reached: np.ndarray, fall: np.ndarray,
                   leg_contact: np.ndarray | None) -> dict[str, np.ndarray]:
    """What a body-contact failure was: ``contact_part`` [B] (:data:`CONTACT_PARTS`; 2 where ``leg_contact``
    [B, T] is None) and ``walked_on`` [B] (the rollout reached the goal after the contact step ``first`` [B]
    and before any ``fall`` [B, T] from that step on (env terminations included): a graze the robot walked
    through, not a crash). ``reached`` [B, T]: progress at or past the goal distance."""
    b, t = reached.shape
    is_contact = reason == BODY_CONTACT
    step = np.minimum(first, t - 1)
    on_leg = np.zeros(b, bool) if leg_contact is None else np.asarray(leg_contact, bool)[np.arange(b), step]
    part = np.where(is_contact, np.where(on_leg, 1, 2), 0)
    after = np.arange(t)[None, :] > first[:, None]
    goal_step = np.where((reached & after).any(axis=1), (reached & after).argmax(axis=1), t)
    from_contact = np.arange(t)[None, :] >= first[:, None]  # an env termination at the contact step ends it
    fall_step = np.where((fall & from_contact).any(axis=1), (fall & from_contact).argmax(axis=1), t)
    walked_on = is_contact & (goal_step < t) & (goal_step < fall_step)
    return {"contact_part": part, "walked_on": walked_on}


def contact_part_counts(part: np.ndarray) -> dict[str, int]:
    """``contact_part`` [B] -> {"leg": n, "upper_body": n} (body-contact failures by part)."""
    part = np.asarray(part)
    return {name: int(np.sum(part == code)) for code, name in CONTACT_PARTS.items() if code}


def wilson_interval(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (good at 0 and n, unlike the normal approximation).

    Returns (low, high). trials == 0 gives (0, 1).
    """
    if trials <= 0:
        return 0.0, 1.0
    if not 0 <= successes <= trials:
        raise ValueError(f"successes={successes} must be within [0, trials={trials}]")
    z = _normal_quantile(0.5 + confidence / 2)
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def _normal_quantile(p: float) -> float:
    """Standard normal quantile by bisection on erf (no scipy needed; 1e-12 accurate)."""
    lo, hi = -10.0, 10.0
    for _ in range(200):
        mid = (lo + hi) / 2
        if 0.5 * (1 + math.erf(mid / math.sqrt(2))) < p:
            lo = mid
        else:
            hi = mid
    return (lo + hi) / 2


def summarize(success: np.ndarray, reason: np.ndarray, confidence: float = 0.95) -> dict:
    """Success ratio, Wilson interval, and failure-reason counts of a batch of judged rollouts."""
    success = np.asarray(success, dtype=bool)
    n = int(success.size)
    k = int(success.sum())
    low, high = wilson_interval(k, n, confidence)
    counts = {name: int(np.sum(np.asarray(reason) == code)) for code, name in REASON_NAMES.items()}
    return {"n": n, "successes": k, "ratio": k / n if n else float("nan"), "ci_low": low, "ci_high": high,
            "reasons": counts}


# ----------------------------------------------------------------------------------------------
# Reports and figures (used by stage 04)
# ----------------------------------------------------------------------------------------------
def success_table_markdown(cells: list[dict], provenance: dict, device: str, backend: str = "mjx") -> str:
    """Markdown table scenario x (method, mode) of success ratio with 95 % Wilson interval; ``backend``: the
    env's physics the rollouts ran on (gaphl.sim.physics)."""
    scenarios = list(dict.fromkeys(c["scenario"] for c in cells))
    columns = list(dict.fromkeys((c["method"], c["mode"]) for c in cells))
    by = {(c["scenario"], c["method"], c["mode"]): c for c in cells}
    lines = ["# Success ratios (stage 04_eval_sim)", "",
             f"Device: {device}, physics: {backend}. Each cell: successes / rollouts = ratio [95 % Wilson "
             "interval]. Modes: `height_noisy` = the env's noisy ground-truth height map (training "
             "distribution); `unet` = depth camera -> raw height map -> U-Net -> policy, all in the env "
             "loop. Criterion: "
             "gaphl.evaluation.protocol.", "",
             "Policies: " + ", ".join(f"`{m}` (iteration {p.get('iteration')}, "
                                      f"{p.get('env_steps')} env steps)"
                                     for m, p in provenance.items()), "",
             "| scenario | " + " | ".join(f"{m} / {mode}" for m, mode in columns) + " |",
             "|---|" + "---|" * len(columns)]
    for s in scenarios:
        row = [s]
        for m, mode in columns:
            c = by.get((s, m, mode))
            row.append("-" if c is None else
                       f"{c['successes']}/{c['n']} = {c['ratio']:.2f} [{c['ci_low']:.2f}, "
                       f"{c['ci_high']:.2f}]")
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "Failure reasons (counts) and mean distance travelled:", "",
              "| scenario | method | mode | " + " | ".join(REASON_NAMES.values()) + " | mean distance m |",
              "|---|---|---|" + "---|" * (len(REASON_NAMES) + 1)]
    for c in cells:
        lines.append(f"| {c['scenario']} | {c['method']} | {c['mode']} | "
                     + " | ".join(str(c["reasons"][n]) for n in REASON_NAMES.values())
                     + f" | {c['mean_distance_m']:.2f} |")
    return "\n".join(lines + _contact_table(cells) + _joint_table(cells)) + "\n"


def _contact_table(cells: list[dict]) -> list[str]:
    """The body-contact failures of each cell by part, and how many of them reached the goal afterwards
    without a fall (a graze walked through); empty when no cell recorded the part or none failed so."""
    rows = [c for c in cells if c.get("body_contact_parts") and c["reasons"].get("body_contact")]
    if not rows:
        return []
    lines = ["", "Body-contact failures by part (leg: a thigh or shin touched the terrain; upper body: a "
             "torso, head or arm geom reached it), and how many of them reached the goal afterwards without "
             "a fall:", "", "| scenario | method | mode | body_contact | leg | upper body | walked on |",
             "|---|---|---|---|---|---|---|"]
    for c in rows:
        p = c["body_contact_parts"]
        lines.append(f"| {c['scenario']} | {c['method']} | {c['mode']} | {c['reasons']['body_contact']} | "
                     f"{p.get('leg', 0)} | {p.get('upper_body', 0)} | {c['body_contact_walked_on']} |")
    return lines


def _joint_table(cells: list[dict]) -> list[str]:
    """The joints of each cell's joint-limit failures (``right_ankle_pitch>hi``: past its upper stop) and
    torque-limit failures (the joint saturated longest in the failing run), rollouts each, most first; empty
    when no cell failed so."""
    def names(counts: dict | None) -> str:
        return ", ".join(f"{name} {n}" for name, n in (counts or {}).items())
    rows = [c for c in cells if c.get("joint_limit_joints") or c.get("torque_limit_joints")]
    if not rows:
        return []
    lines = ["", "Joint-limit and torque-limit failures by joint (rollouts):", "",
             "| scenario | method | mode | joint_limit | at | torque_limit | at |",
             "|---|---|---|---|---|---|---|"]
    for c in rows:
        r = c["reasons"]
        lines.append(f"| {c['scenario']} | {c['method']} | {c['mode']} | {r.get('joint_limit', 0)} | "
                     f"{names(c.get('joint_limit_joints'))} | {r.get('torque_limit', 0)} | "
                     f"{names(c.get('torque_limit_joints'))} |")
    return lines


def cell_line(c: dict) -> str:
    """One cell's summary as one console line: method, mode, scenario, successes / n = ratio [95 % CI],
    mean distance, failure reasons."""
    return (f"{c['method']:11s} {c['mode']:12s} {c['scenario']:28s} {c['successes']:4d}/{c['n']:<4d} "
            f"= {c['ratio']:.3f} [{c['ci_low']:.3f}, {c['ci_high']:.3f}]  "
            f"dist {c['mean_distance_m']:.2f} m  reasons {c['reasons']}"
            + (f"  joint limit at {c['joint_limit_joints']}" if c.get("joint_limit_joints") else "")
            + (f"  torque limit at {c['torque_limit_joints']}" if c.get("torque_limit_joints") else "")
            + (f"  body contact {c['body_contact_parts']}, {c['body_contact_walked_on']} walked on"
               if c["reasons"].get("body_contact") and "body_contact_parts" in c else ""))


def write_success(out_dir, cells: list[dict], provenance: dict, device: str, settings: dict) -> None:
    """Stage 04's tables: ``success.json`` (cells, provenance, device, settings), ``success.md``
    (``success_table_markdown``) and the bar charts ``success_<mode>.png`` in ``out_dir``."""
    write_json_atomic(Path(out_dir) / "success.json",
                      {"cells": cells, "provenance": provenance, "device": device, "args": settings})
    (Path(out_dir) / "success.md").write_text(
        success_table_markdown(cells, provenance, device, settings.get("backend", "mjx")))
    plot_success_bars(cells, out_dir)


def plot_success_bars(cells: list[dict], out_dir) -> list:
    """One grouped bar chart per perception mode (scenarios on x, one bar per method, 95 % CI whiskers)."""
    import matplotlib

    matplotlib.use("Agg")
    from pathlib import Path

    import matplotlib.pyplot as plt

    written = []
    for mode in dict.fromkeys(c["mode"] for c in cells):
        sub = [c for c in cells if c["mode"] == mode]
        scenarios = list(dict.fromkeys(c["scenario"] for c in sub))
        methods = list(dict.fromkeys(c["method"] for c in sub))
        width = 0.8 / max(len(methods), 1)
        fig, ax = plt.subplots(figsize=(max(6, 1.6 * len(scenarios)), 3.6))
        for j, m in enumerate(methods):
            xs, ys, lo, hi = [], [], [], []
            for i, s in enumerate(scenarios):
                c = next((c for c in sub if c["scenario"] == s and c["method"] == m), None)
                if c is None:
                    continue
                xs.append(i + (j - (len(methods) - 1) / 2) * width)
                ys.append(c["ratio"])
                lo.append(c["ratio"] - c["ci_low"])
                hi.append(c["ci_high"] - c["ratio"])
            ax.bar(xs, ys, width, yerr=[lo, hi], capsize=2, label=m)
        ax.set_xticks(range(len(scenarios)), scenarios, rotation=20, ha="right", fontsize=8)
        ax.set_ylim(0, 1.05)
        ax.set_ylabel("success ratio")
        ax.set_title(f"success ratio ({mode})")
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = Path(out_dir) / f"success_{mode}.png"
        save_figure_atomic(fig, path, dpi=120)
        plt.close(fig)
        written.append(path)
    return written


def gait_trace_title(series: dict) -> str:
    """What the trace really covers: its length, the distance walked along the flat -> stairs up -> turn ->
    stairs down course, and whether a turn was commanded within it (a short trace never reaches the
    stairs)."""
    t = np.asarray(series["time_s"])
    x = np.asarray(series.get("base_x_m", [0.0]))
    turns = bool(np.any(np.abs(np.asarray(series["command_yaw_rad_s"])) > 0))
    return (f"gait trace ({series.get('method')}): {t[-1] + (t[1] - t[0] if t.size > 1 else 0):.0f} s, "
            f"{round(float(x[-1] - x[0]), 1) + 0.0:.1f} m along the flat -> stairs up -> turn -> "
            "stairs down course"
            + ("" if turns else ", no turn commanded yet"))


def plot_gait_trace(series: dict, path) -> None:
    """Commanded vx / yaw rate and post-processed gait frequency over time (the paper's
    adaptive-gait figure)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.asarray(series["time_s"])
    fig, ax = plt.subplots(figsize=(8, 3))
    ax.plot(t, series["command_vx_m_s"], label="command vx (m/s)", color="tab:blue")
    ax.plot(t, series["command_yaw_rad_s"], label="command yaw rate (rad/s)", color="tab:blue", ls=":")
    ax.plot(t, series["gait_frequency_hz"], label="gait frequency (Hz)", color="tab:orange")
    done = np.flatnonzero(np.asarray(series["done"]))
    for d in done:
        ax.axvline(t[d], color="red", lw=0.8, alpha=0.5)
    ax.set_xlabel("time (s)")
    ax.set_title(gait_trace_title(series) + (" [red: episode ended]" if done.size else ""), fontsize=9)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=120)
    plt.close(fig)


def plot_terrain_levels(curves_dir, path) -> bool:
    """Terrain level during training for every method in a stage-01 curves/ folder
    (teacher and student envs)."""
    import json
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    found = False
    for f in sorted(Path(curves_dir).glob("*/metrics.jsonl")):
        rows = [json.loads(line) for line in f.read_text().splitlines() if line.strip()]
        for role, ls in (("teacher", "-"), ("student", "--")):
            pts = [(r["iteration"], r[f"terrain_level/{role}"]) for r in rows
                   if r.get(f"terrain_level/{role}") is not None and "iteration" in r]
            if pts:
                found = True  # a single logged point gets a marker (a line of one point is invisible)
                ax.plot(*zip(*pts, strict=True), ls=ls, marker="o" if len(pts) == 1 else None,
                        label=f"{f.parent.name}-{role}")
    ax.set_xlabel("iteration")
    ax.set_ylabel("mean terrain level")
    if say_if_empty(ax, found, "no terrain level logged in curves/"):
        ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=120)
    plt.close(fig)
    return found
