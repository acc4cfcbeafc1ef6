"""Training recipes: named, documented presets of the env, the trainer and the networks (stage 01's
``--recipe``).

``paper`` is the paper's Table-reward setup as printed (positive-clipped sum, the paper's weights and gains as
this repository chose them for the paper's robot), kept selectable so every departure stays visible. The
``walk_*`` recipes are the departures that make the humanoid walk in this simulator, each a named setting
of :class:`gaphl.sim.env.EnvConfig`, :class:`gaphl.rl.ppo.PPOConfig` or
:class:`gaphl.rl.networks.NetworkConfig` whose reason is measured in results/train/walk.md and listed in
README's "Departures from the paper":

| setting | paper | walk | why (measured) |
| --- | --- | --- | --- |
| ``only_positive_rewards`` | True | False | clipped per-step reward is 0 at every logged iteration |
| ``pd_gains`` | stiff | soft | knee kp 1000 x init noise -> vibration, ~9/s of motion penalties |
| ``feet_air_time`` scale | 0.03 | 1.0 | nothing paid for stepping |
| ``feet_swing_height`` scale | - | 1.0 | clock-driven swing (Playground ``feet_phase``) |
| ``foothold_needs_edge`` | False | True | feet_hold / stair_flat paid a motionless robot on flat ground |
| ``init_noise_std`` (legs / upper body) | 1.0 | 0.5 / 0.2 | noise-driven penalties of a fresh policy |
| ``command_curriculum`` | off | forward first | 45 % backward commands from step 0 |
| terrain | 6 types, levels 0-3 | flat (plane only), then >= 40 % stairs, levels 0-2 | level fell to 0 by it. 20 |
| penalty factor / gate | by iteration | by measured tracking + survival / terrain level | gate opened before the teacher walked |
| ``obs_std_eps`` (normalizer std floor) | 1e-4 (0.01) | 1e-2 (0.1) | a flat height map is 425 near-constant cells moving together; the 0.1 floor keeps them within +-0.5 after normalization (measured on the CPU screening batch). It does *not* lift the learning rate off its 1e-5 floor: that is the KL rule at work (one fresh Adam step at 1e-5 already moves the policy by KL 7e-5; results/train/walk.md) |

``walk_flat_v2`` (issue #23) pays for moving, not for marching: walk_flat stepped in place at 33.5 M env steps
(0.044 m/s under a 0.5 m/s command) while its clock term paid the marching robot in full. Its departures from
walk_flat (the anchors' sources in results/train/walk.md):

| setting | walk_flat | walk_flat_v2 | why |
| --- | --- | --- | --- |
| ``gait_rewards_need_progress`` | False | True | air time, swing height, arm swing x clip(v_along / v_cmd, 0, 1) |
| ``low_speed`` scale | - | 1.0 | humanoid-gym's -1 / +1.2 / -2 slower-than-commanded term |
| ``tracking_lin_vel`` / ``tracking_ang_vel`` | 1.0 / 0.5 | 2.0 / 1.0 | >= 2 x the positive gait weights (mjlab v1: 2 / 2) |
| ``feet_air_time`` / ``feet_swing_height`` | 1.0 / 1.0 | 0.4 / 0.5 | IsaacLab G1 0.75 x 0.4 s cap: at most 0.3 /s of gait pay |

``walk_flat_v2_noclock`` is the same without the clock-following terms (``feet_swing_height``,
``contact_swing_track`` at 0), as IsaacLab's and mjlab's G1 recipes walk without one; the policy still sees
the clock and sets the gait frequency. ``walk_terrain_v2`` (``_noclock``) is walk_terrain with v2's (noclock's)
rewards: the climbing phase that continues ``checkpoints/walk_flat_v2_noclock_h100``.

``walk_terrain_v3_noclock`` (continue from ``checkpoints/walk_terrain_h200``) adds ``foot_clearance`` -1.0
(target 0.10 m above the terrain under the sole): 134 M env steps of terrain (walk_terrain_v2_noclock) left
stairs up at mean level 0.38 (risers ~6 cm) while stairs down reached 1.67, and stage 04's stairs20 failures
are ankle pitch with the toes on the tread's edge and body contact at the first risers
(results/train/walk.md): the policy shuffles (swing apex 2.9 cm, air time 0.11 s: scripts/gait_diag.py) and
stubs the riser. mjlab v1's G1 recipe shapes clearance with a penalty (foot_clearance -2.0, foot_swing_height
-0.25; ../shared/anchors/walking-recipes.md).

A recipe fixes the fields it names; stage 01 refuses a flag that contradicts them (see :func:`apply`).
"""  # noqa: E501 (markdown table rows cannot wrap)

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from gaphl.sim import env as env_lib
from gaphl.sim import rewards as R
from gaphl.sim import terrain as T

STAIRS_WEIGHTED_TERRAINS = (
    "flat", "rough", "stepping_stones", "gaps",
    "pyramid_stairs_up", "pyramid_stairs_up", "pyramid_stairs_down", "pyramid_stairs_down",
)
"""Terrain types of the terrain phase, drawn uniformly from this tuple: 4 of 8 (50 %) are stairs."""


@dataclasses.dataclass(frozen=True)
class Recipe:
    name: str
    description: str
    env: env_lib.EnvConfig
    ppo: Mapping[str, Any]
    """PPOConfig fields this recipe fixes."""
    network: Mapping[str, Any]
    """NetworkConfig fields this recipe fixes."""


def _walk_scales() -> dict[str, float]:
    s = R.default_scales()
    s.update({"feet_air_time": 1.0, "feet_swing_height": 1.0})
    return s


def _walk_env(**kw) -> env_lib.EnvConfig:
    return dataclasses.replace(
        env_lib.default_config(), only_positive_rewards=False, pd_gains="soft", foothold_needs_edge=True,
        command_curriculum=True, reward_scales=_walk_scales(), **kw)


def _walk_v2_scales(clock: bool = True) -> dict[str, float]:
    s = _walk_scales()
    s.update({"tracking_lin_vel": 2.0, "tracking_ang_vel": 1.0, "feet_air_time": 0.4,
              "feet_swing_height": 0.5,
              "low_speed": 1.0})
    if not clock:
        s.update({"feet_swing_height": 0.0, "contact_swing_track": 0.0})
    return s


def _walk_v2_env(clock: bool = True, **kw) -> env_lib.EnvConfig:
    return dataclasses.replace(_walk_env(**kw), gait_rewards_need_progress=True,
                               reward_scales=_walk_v2_scales(clock))


FOOT_CLEARANCE_SCALE = -1.0
"""walk_terrain_v3's foot_clearance weight: a foot dragged at >= 0.3 m/s on the ground costs 1.0 /s, half the
tracking weight (2.0); a 10 cm lift costs nothing."""


def _walk_v3_env(**kw) -> env_lib.EnvConfig:
    cfg = _walk_v2_env(clock=False, **kw)
    scales = {**cfg.reward_scales, "foot_clearance": FOOT_CLEARANCE_SCALE}
    return dataclasses.replace(cfg, reward_scales=scales)


JOINT_POS_LIMITS_SCALE = -1.0
"""walk_terrain_v4_limits' joint_pos_limits weight (the default -0.2): the anchors' dof_pos_limits -1.0
(IsaacLab G1 and mjlab G1, soft factor 0.9; ../shared/anchors/walking-recipes.md); stage 04's stairs cells
from 12 cm up fail by the ankle-pitch joint limit, not by falls (results/train/walk.md, session 16)."""


def _walk_v4_env(limits: bool = False, **kw) -> env_lib.EnvConfig:
    cfg = dataclasses.replace(_walk_v3_env(**kw), heading_command=True)
    if limits:
        cfg = dataclasses.replace(cfg, reward_scales={**cfg.reward_scales,
                                                      "joint_pos_limits": JOINT_POS_LIMITS_SCALE})
    return cfg


def _walk_v5_env(**kw) -> env_lib.EnvConfig:
    return dataclasses.replace(_walk_v4_env(limits=True, **kw), terminate_past_joint_stop=True)


STIFF_STOP_TIMECONST_S = 0.01
"""The v6 recipes' hard-stop time constant (``EnvConfig.joint_limit_timeconst_s``; MuJoCo's default 0.02): the
stiffest MuJoCo steps at the 5 ms timestep. At 0.02 the stops give under body-weight loads: a static 60 Nm
holds the ankle pitch 0.049 rad past its stop (0.012 at 0.01), and the 5121 teacher passes a stop by more
than stage 04's 0.05 rad in 62-100 % of its stairs-up training episodes with the PD target inside the range
in 80-100 % of them (the load, not the policy, drives the joint there); at 0.01 in 0-31 %, with the same
promotion odds (results/train/walk.md, session 19)."""


def _walk_v6_env(stop: bool = False, **kw) -> env_lib.EnvConfig:
    return dataclasses.replace(_walk_v4_env(limits=True, **kw),
                               joint_limit_timeconst_s=STIFF_STOP_TIMECONST_S, terminate_past_joint_stop=stop)


LEG_CONTACT_SCALE = -10.0
"""walk_terrain_v7_legpen's undesired_contacts weight (the paper's -1.5): 5x the tracking weight, against a
thigh/shin at the terrain, stage 04's main failure after the stiff stops: every body-contact failure of the
5735 stop-arm teacher is a leg (thigh/shin), and it walked on to the goal in 80-100 % of them
(stairs15_backward, stairs20 0.5 and 0.8, gap40: results/train/walk.md, session 20); at -1.5 a graze of
five steps costs about four steps of tracking."""


def _walk_v7_env(terminate: bool, **kw) -> env_lib.EnvConfig:
    cfg = _walk_v6_env(stop=True, **kw)
    if terminate:
        return dataclasses.replace(cfg, terminate_leg_contact=True)
    scales = {**cfg.reward_scales, "undesired_contacts": LEG_CONTACT_SCALE}
    return dataclasses.replace(cfg, reward_scales=scales)


TORQUE_LIMITS_SCALE = -0.1
"""The v8 recipes' joint_torque_limits weight (the paper's -0.01 per N m the limits clip away): with leg
contacts judged in training (v7) stage 04's failures moved to sustained torque saturation (more than 0.5 s):
the leg-termination arm's teacher fails 70 of its 768 rollouts so (gap40 35, the waist pitch; stairs10 29, an
ankle pitch; its gap40 leg contacts went from 22 to 0), the penalty arm's 19, the 5735 policy they came from
9; at -0.01 the term averaged 0.6 % of tracking in training, and the failing joint is 17 (ankle pitch) to 30 N
m (waist pitch) past its 60 N m limit across the failing run (scripts/torque_excess.py): 0.17-0.31 a step
against 2.0 of tracking. At -0.1 a 10 N m excess costs half the tracking weight a step (results/train/walk.md,
session 21)."""


def _walk_v8_env(terminate_leg: bool, **kw) -> env_lib.EnvConfig:
    cfg = _walk_v7_env(terminate=True, **kw) if terminate_leg else _walk_v6_env(stop=True, **kw)
    return dataclasses.replace(cfg, reward_scales={**cfg.reward_scales,
                                                   "joint_torque_limits": TORQUE_LIMITS_SCALE})


STUDENT_RATIO_MAX_HIGH = 0.8
"""walk_terrain_v8_leg_torque_student08's final student share lambda (the default 0.5; the paper's lambda_k
ranges over [0, 1]): the 5735 student trails its teacher by 40 rollouts of 768 in stage 04, 43 on the
15 cm stairs backward alone, and not for its map's noise (with the three noise terms at 0 it gains 1 of 128
there: scripts/student_clean_map.py, results/train/walk.md, session 21); more of the rollouts are the
student's own."""


YAW_TRACKING_SHARPNESS_HIGH = 16.0
"""walk_terrain_v9_yawsharp_noclock's k in tracking_ang_vel = exp(-k (w_cmd - w_z)^2) (the paper's 4): under
stage 04's held yaw rate of 0 the 6771 policy (student08) turns 4.4 deg/s (0.078 rad/s) on flat ground,
teacher and student alike (44 deg in 10 s, 1.3-1.5 m sideways: scripts/gait_diag.py); its student then times
out on stage 04's flat cell in 43 and 51 of 128 rollouts (seeds 1, 2) and reaches 128 of 128 with the heading
held; in training the heading controller hides the drift as a heading offset. Per step the error is mostly
the gait's yaw oscillation (rms 0.17 / 0.25 rad/s, teacher / student, at commands under 0.1 rad/s in its
training env: scripts/yaw_probe.py), and for an error b + o with o ~ N(0, s^2) the term's mean is (1 + 2 k
s^2)^-1/2 exp(-k b^2 / (1 + 2 k s^2)): the bias b sees k / (1 + 2 k s^2), 3.2 -> 8.1 (teacher) and 2.7 -> 5.3
(student) from k 4 to 16, so k = 16 doubles the price of the drift, and the oscillation is paid for too (the
term's mean 0.86 -> 0.67, teacher; results/train/walk.md, session 23)."""


YAW_MEAN_TRACKING_SCALE = 1.0
"""walk_terrain_v9_yawmean_noclock's tracking_ang_vel_mean weight (a term beyond the paper's table; the
per-step tracking_ang_vel's weight in the v2 recipes): exp(-16 e_mean^2) of the yaw-rate error averaged over
about a gait cycle (EnvConfig.yaw_error_filter_s, 1 s), which the gait's yaw oscillation (rms 0.17 / 0.25
rad/s per step, scripts/yaw_probe.py) does not reach: 6771's drift of 0.078 rad/s costs 9 % of it a step,
against about 2 % of the per-step term (results/train/walk.md, session 23)."""


GAIT_SHAPING_TERMS = R.PROGRESS_GATED_TERMS
"""The positive-valued gait-shaping terms whose weights tracking must exceed twice over in the v2 recipes."""

_FLAT = {"plane_only": True, "terrain_types": ("flat",), "initial_level_max": 0, "curriculum_enabled": False}

_WALK_PPO = {"curriculum": "performance", "penalty_scale_start": 0.1, "gate_mode": "performance",
             "obs_std_eps": 1e-2}
_WALK_NET = {"init_noise_std": 0.5, "init_noise_std_upper_body": 0.2}
_V8_LEG_ENV = _walk_v8_env(terminate_leg=True, terrain_types=STAIRS_WEIGHTED_TERRAINS, initial_level_max=2)
"""walk_terrain_v8_leg_torque_noclock's MDP, which student08 and the v9 arms keep."""
_STUDENT08_PPO = {**_WALK_PPO, "student_ratio_max": STUDENT_RATIO_MAX_HIGH}
_V9_YAWMEAN_ENV = dataclasses.replace(_V8_LEG_ENV, reward_scales={
    **_V8_LEG_ENV.reward_scales, "tracking_ang_vel_mean": YAW_MEAN_TRACKING_SCALE})
"""walk_terrain_v9_yawmean_noclock's MDP, which the v10 arm keeps."""

RECIPES: dict[str, Recipe] = {
    "paper": Recipe(
        "paper", "the paper's Table rewards as printed: positive clip, stiff gains, all six "
                 "terrains from step 0",
        env_lib.default_config(), {}, {}),
    "paper_flat": Recipe(
        "paper_flat", "the paper's MDP on the flat plane (the CPU screening's control arm against walk_flat)",
        dataclasses.replace(env_lib.default_config(), plane_only=True, terrain_types=("flat",),
                            initial_level_max=0,
                            curriculum_enabled=False), {}, {}),
    "walk_flat": Recipe(
        "walk_flat", "walking phase: flat plane only, forward-first commands, no clip, soft gains, "
                     "swing + air time",
        _walk_env(**_FLAT), _WALK_PPO, _WALK_NET),
    "walk_terrain": Recipe(
        "walk_terrain", "climbing phase (continue from walk_flat): >= 40 % stairs, levels 0-2 at "
                        "first, 4 slots",
        _walk_env(terrain_types=STAIRS_WEIGHTED_TERRAINS, initial_level_max=2),
        _WALK_PPO, _WALK_NET),
    "walk_flat_v2": Recipe(
        "walk_flat_v2", "walk_flat paying for moving: gait terms x measured forward progress, low_speed, "
        "tracking 2x the gait weights", _walk_v2_env(**_FLAT), _WALK_PPO, _WALK_NET),
    "walk_flat_v2_noclock": Recipe(
        "walk_flat_v2_noclock", "walk_flat_v2 without the clock-following terms (swing height, "
                                "contact-swing)",
        _walk_v2_env(clock=False, **_FLAT), _WALK_PPO, _WALK_NET),
    "walk_terrain_v2": Recipe(
        "walk_terrain_v2", "climbing phase with walk_flat_v2's rewards (continue from walk_flat_v2)",
        _walk_v2_env(terrain_types=STAIRS_WEIGHTED_TERRAINS, initial_level_max=2), _WALK_PPO, _WALK_NET),
    "walk_terrain_v2_noclock": Recipe(
        "walk_terrain_v2_noclock", "climbing phase with walk_flat_v2_noclock's rewards (continue from "
                                   "checkpoints/walk_flat_v2_noclock_h100, the first policy that walks)",
        _walk_v2_env(clock=False, terrain_types=STAIRS_WEIGHTED_TERRAINS, initial_level_max=2),
        _WALK_PPO, _WALK_NET),
    "walk_terrain_v3_noclock": Recipe(
        "walk_terrain_v3_noclock", "walk_terrain_v2_noclock + foot_clearance (a foot carried forward lower "
                                   "than 10 cm over the terrain is punished; continue from "
                                   "checkpoints/walk_terrain_h200)",
        _walk_v3_env(terrain_types=STAIRS_WEIGHTED_TERRAINS, initial_level_max=2), _WALK_PPO, _WALK_NET),
    "walk_terrain_v4_noclock": Recipe(
        "walk_terrain_v4_noclock", "walk_terrain_v3_noclock with heading commands (IsaacLab's: the yaw rate "
                                   "steers to a drawn heading, so the terrain curriculum's distance rule can "
                                   "promote; continued from checkpoints/walk_terrain_clear_h100)",
        _walk_v4_env(terrain_types=STAIRS_WEIGHTED_TERRAINS, initial_level_max=2), _WALK_PPO, _WALK_NET),
    "walk_terrain_v4_limits_noclock": Recipe(
        "walk_terrain_v4_limits_noclock", "walk_terrain_v4_noclock + joint_pos_limits -1.0 (the anchors' "
                                          "weight; stage 04's stairs end at the ankle-pitch limit)",
        _walk_v4_env(limits=True, terrain_types=STAIRS_WEIGHTED_TERRAINS, initial_level_max=2), _WALK_PPO,
        _WALK_NET),
    "walk_terrain_v5_stop_noclock": Recipe(
        "walk_terrain_v5_stop_noclock",
        "walk_terrain_v4_limits_noclock + a joint more than 0.05 rad past its hard stop ends the episode "
        "(stage 04's joint-limit failure, judged in training: the v4 teacher passes a stop in 62-100 % of "
        "its stairs-up training episodes; continue from checkpoints/walk_terrain_head_h100)",
        _walk_v5_env(terrain_types=STAIRS_WEIGHTED_TERRAINS, initial_level_max=2), _WALK_PPO, _WALK_NET),
    "walk_terrain_v6_stiff_noclock": Recipe(
        "walk_terrain_v6_stiff_noclock",
        "walk_terrain_v4_limits_noclock with hard stops of 0.01 s (MuJoCo's default 0.02 s gives 0.05 rad "
        "under the robot's loads: stage 04 judged the stops' give; continue from "
        "checkpoints/walk_terrain_head_h100)",
        _walk_v6_env(terrain_types=STAIRS_WEIGHTED_TERRAINS, initial_level_max=2), _WALK_PPO, _WALK_NET),
    "walk_terrain_v6_stiff_stop_noclock": Recipe(
        "walk_terrain_v6_stiff_stop_noclock",
        "walk_terrain_v6_stiff_noclock + a joint more than 0.05 rad past its (stiff) stop ends the episode",
        _walk_v6_env(stop=True, terrain_types=STAIRS_WEIGHTED_TERRAINS, initial_level_max=2), _WALK_PPO,
        _WALK_NET),
    "walk_terrain_v7_leg_noclock": Recipe(
        "walk_terrain_v7_leg_noclock",
        "walk_terrain_v6_stiff_stop_noclock + a thigh or shin at the terrain ends the episode (stage 04's "
        "leg body-contact failure, judged in training; continue from "
        "checkpoints/walk_terrain_stiff_stop_h100)",
        _walk_v7_env(terminate=True, terrain_types=STAIRS_WEIGHTED_TERRAINS, initial_level_max=2), _WALK_PPO,
        _WALK_NET),
    "walk_terrain_v7_legpen_noclock": Recipe(
        "walk_terrain_v7_legpen_noclock",
        "walk_terrain_v6_stiff_stop_noclock with undesired_contacts at -10 (the paper's -1.5): a thigh or "
        "shin at the terrain costs 5x the tracking weight; continue from "
        "checkpoints/walk_terrain_stiff_stop_h100",
        _walk_v7_env(terminate=False, terrain_types=STAIRS_WEIGHTED_TERRAINS, initial_level_max=2), _WALK_PPO,
        _WALK_NET),
    "walk_terrain_v8_leg_torque_noclock": Recipe(
        "walk_terrain_v8_leg_torque_noclock",
        "walk_terrain_v7_leg_noclock with joint_torque_limits at -0.1 (the paper's -0.01): sustained torque "
        "saturation, the v7 arms' new stage-04 failure, paid for; continue from "
        "checkpoints/walk_terrain_stiff_stop_h100",
        _V8_LEG_ENV, _WALK_PPO, _WALK_NET),
    "walk_terrain_v8_torque_noclock": Recipe(
        "walk_terrain_v8_torque_noclock",
        "walk_terrain_v6_stiff_stop_noclock (the 5735 policy's recipe) with joint_torque_limits at -0.1 (the "
        "paper's -0.01): the leg termination's control arm; continue from "
        "checkpoints/walk_terrain_stiff_stop_h100",
        _walk_v8_env(terminate_leg=False, terrain_types=STAIRS_WEIGHTED_TERRAINS, initial_level_max=2),
        _WALK_PPO, _WALK_NET),
    "walk_terrain_v8_leg_torque_student08_noclock": Recipe(
        "walk_terrain_v8_leg_torque_student08_noclock",
        "walk_terrain_v8_leg_torque_noclock with the student on 0.8 of the envs (lambda max; 0.5 before): "
        "the student, the deployed actor, trails the teacher not for its map's noise; continue from "
        "checkpoints/walk_terrain_leg_torque_h100",
        _V8_LEG_ENV, _STUDENT08_PPO, _WALK_NET),
    "walk_terrain_v9_yawmean_noclock": Recipe(
        "walk_terrain_v9_yawmean_noclock",
        "walk_terrain_v8_leg_torque_student08_noclock + tracking_ang_vel_mean 1.0 (the yaw-rate error "
        "averaged over about a gait cycle, exp(-16 e^2)): the policy turns 4.4 deg/s under a held yaw rate "
        "of 0; continue from checkpoints/walk_terrain_student08_h200",
        _V9_YAWMEAN_ENV, _STUDENT08_PPO, _WALK_NET),
    "walk_terrain_v10_yawmean_torque_noclock": Recipe(
        "walk_terrain_v10_yawmean_torque_noclock",
        "walk_terrain_v9_yawmean_noclock + a joint saturated longer than 0.5 s in a row ends the episode "
        "(stage 04's torque-limit failure, judged in training): 7343's student fails the gaps at the waist "
        "pitch's torque limit; continue from checkpoints/walk_terrain_yawmean_h200",
        dataclasses.replace(_V9_YAWMEAN_ENV, terminate_torque_saturation=True), _STUDENT08_PPO, _WALK_NET),
    "walk_terrain_v9_yawsharp_noclock": Recipe(
        "walk_terrain_v9_yawsharp_noclock",
        "walk_terrain_v8_leg_torque_student08_noclock with the yaw-rate tracking 4x sharper (k 16, the "
        "paper's 4): the policy turns 4.4 deg/s under a held yaw rate of 0; continue from "
        "checkpoints/walk_terrain_student08_h200",
        dataclasses.replace(_V8_LEG_ENV, yaw_tracking_sharpness=YAW_TRACKING_SHARPNESS_HIGH),
        _STUDENT08_PPO, _WALK_NET),
}


def get(name: str) -> Recipe:
    if name not in RECIPES:
        raise ValueError(f"unknown recipe {name!r}; choose from {sorted(RECIPES)}")
    return RECIPES[name]


def apply(recipe: Recipe, kind: str, config: Any, defaults: Any) -> Any:
    """``config`` (a PPOConfig or NetworkConfig from stage 01's ``--ppo.*`` / ``--network.*`` flags) with the
    recipe's ``kind`` ("ppo" | "network") fields set. A flag that differs from the dataclass default *and*
    from the recipe's value is an error naming both (a recipe's field is never silently overridden)."""
    fixed = dict(getattr(recipe, kind))
    names = {f.name for f in dataclasses.fields(config)}
    unknown = set(fixed) - names
    if unknown:
        raise KeyError(f"recipe {recipe.name!r} sets unknown {type(config).__name__} fields "
                       f"{sorted(unknown)}")
    for k, v in fixed.items():
        given, default = getattr(config, k), getattr(defaults, k)
        if given != default and given != v:
            raise ValueError(f"--{kind}.{k.replace('_', '-')} {given!r} contradicts recipe {recipe.name!r} "
                             f"({k} = {v!r}); drop the flag or choose --recipe paper")
    return dataclasses.replace(config, **fixed)


# ------------------------------------------------------------------------------------------ (de)serialization
def env_config_to_dict(cfg: env_lib.EnvConfig) -> dict:
    """JSON-able dict of an EnvConfig (nested dataclasses as dicts, tuples as lists)."""
    return dataclasses.asdict(cfg)


def env_config_from_dict(d: Mapping) -> env_lib.EnvConfig:
    """Inverse of :func:`env_config_to_dict`; unknown keys are an error naming them."""
    from gaphl.sim import gait, randomize

    fields = {f.name: f for f in dataclasses.fields(env_lib.EnvConfig)}
    unknown = set(d) - set(fields)
    if unknown:
        raise ValueError(f"env config has unknown keys {sorted(unknown)} (written by a newer gaphl?)")
    kw = {}
    for k, v in d.items():
        if k == "gait":
            kw[k] = gait.GaitConfig(**v)
        elif k == "randomization":
            kw[k] = _dataclass_from(randomize.RandomizationConfig, v)
        elif k == "reward_scales":
            kw[k] = {**{n: 0.0 for n in R.REWARD_TERMS if n not in R.PAPER_TERMS}, **dict(v)}
        elif isinstance(v, list):
            kw[k] = tuple(tuple(x) if isinstance(x, list) else x for x in v)
        else:
            kw[k] = v
    return env_lib.EnvConfig(**kw)


def _dataclass_from(cls, d: Mapping):
    kw = {}
    for f in dataclasses.fields(cls):
        if f.name in d:
            v = d[f.name]
            kw[f.name] = tuple(tuple(x) if isinstance(x, list) else x
                               for x in v) if isinstance(v, list) else v
    return cls(**kw)


def policy_env_config(policy_config: Mapping) -> env_lib.EnvConfig:
    """The MDP a policy folder was trained in (its policy.json's ``env_config``); policy folders written
    before that field existed get the paper's config with the gait flags of their method."""
    if "env_config" in policy_config:
        return env_config_from_dict(policy_config["env_config"])
    gait_on = policy_config.get("method") != "sts_nogait"
    return dataclasses.replace(env_lib.default_config(), gait_action_enabled=gait_on,
                               gait_clock_enabled=gait_on)


def eval_env_config(cfg: env_lib.EnvConfig) -> env_lib.EnvConfig:
    """The env a trained policy is evaluated in: its own MDP (gains, action scale, rewards) on box terrain
    with the default slots (plane-only training models cannot hold stairs), full command ranges."""
    return dataclasses.replace(cfg, plane_only=False, terrain_types=T.TERRAIN_TYPES, command_curriculum=False)


__all__ = ["RECIPES", "Recipe", "apply", "env_config_from_dict", "env_config_to_dict", "eval_env_config",
           "get",
           "policy_env_config"]
