"""PPO settings: the methods of one trainer and :class:`PPOConfig` (the brax layout:
config, losses, train)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Literal, get_args

import jax

from gaphl.core.modes import check_literals

Method = Literal["sts", "cts", "baseline", "sts_nogait"]
METHODS: tuple[str, ...] = get_args(Method)
LrKlRows = Literal["all", "teacher"]
"""Which rows' KL adapts the PPO learning rate (``PPOConfig.lr_kl_rows``)."""
Schedule = Literal["iterations", "performance"]
"""How the penalty factor / command curriculum (``curriculum``) and the switch gate (``gate_mode``)
advance."""
MirrorObsFn = Callable[[Mapping[str, jax.Array]], dict]
MirrorActionFn = Callable[[jax.Array], jax.Array]


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """Trainer settings (defaults: rsl_rl / IsaacLab humanoid rough-terrain PPO)."""

    method: Method = "sts"
    """One of ``METHODS``."""
    num_envs: int = 4096
    """Parallel environments N."""
    unroll_length: int = 24
    """Env steps per env per iteration."""
    num_epochs: int = 5
    """Passes over the rollout per iteration."""
    num_minibatches: int = 4
    """Minibatches per epoch (must divide unroll_length * num_envs)."""
    discount: float = 0.99
    """gamma."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    clip_epsilon: float = 0.2
    """PPO ratio clip and value clip."""
    value_loss_coef: float = 1.0
    """Weight of the (clipped) value loss."""
    entropy_coef: float = 0.005
    """Entropy bonus weight."""
    max_grad_norm: float = 1.0
    """Global-norm gradient clip (both optimizers)."""
    learning_rate: float = 1e-3
    """Initial PPO learning rate (adapted by KL)."""
    desired_kl: float = 0.01
    """Adaptive-KL target; <= 0 disables the adaptation."""
    lr_factor: float = 1.5
    """Multiplicative learning-rate step of the KL adaptation."""
    lr_kl_rows: LrKlRows = "all"
    """Whose KL adapts the learning rate: ``all`` rows of the minibatch (rsl_rl), or the ``teacher``-driven
    rows once the gate has let students act (all rows where a minibatch has none, and for ``baseline``).
    The student rows' KL also moves with the student encoder's L_rec steps between the PPO steps, which the
    PPO learning rate does not control: walk_flat_student_h200 / walk_terrain_h200 after the gate opened had
    student-row KL 0.07-0.33 at the 1e-5 floor while the teacher rows' was 0.002-0.004, so under ``all``
    the rate sat at the floor for 700 iterations (20x below its pre-gate 1.7e-4 .. 5e-5)."""
    min_learning_rate: float = 1e-5
    """Lower bound of the adapted learning rate."""
    max_learning_rate: float = 1e-2
    """Upper bound of the adapted learning rate."""
    student_learning_rate: float = 1e-3
    """Adam learning rate of the student encoder (L_rec)."""
    mirror_loss_weight: float = 0.1
    """Weight of the mirror (symmetry) loss; 0 disables it."""
    normalize_advantages: bool = True
    """Standardize advantages over the whole rollout before the epochs."""
    obs_clip: float = 10.0
    """Normalized observations are clipped to +-obs_clip."""
    normalizer_warmup_iterations: int = 1
    """Iterations at the start that only update the observation normalizer (no SGD step)."""
    obs_std_eps: float = 1e-4
    """Added to the variance of the running normalizer (std floor ~ sqrt(eps))."""
    gate_start_iteration: int = 4000
    """`sts`: iterations with lambda = 0 (teacher-exclusive phase)."""
    gate_ramp_iterations: int = 2000
    """`sts`: iterations over which lambda rises linearly to student_ratio_max (0 = step)."""
    student_ratio_max: float = 0.5
    """`sts`: final student share lambda."""
    cts_student_ratio: float = 0.25
    """`cts`: fixed student share from iteration 0."""
    penalty_scale_start: float = 0.1
    """Penalty curriculum: factor on the negative reward terms at iteration 0
    (rewards.penalty_curriculum_scale)."""
    penalty_ramp_iterations: int = 2000
    """Iterations over which that factor rises linearly to 1 (0: the paper's weights from the start)."""
    curriculum: Schedule = "iterations"
    """How the penalty factor (and the env's command curriculum) advance: "iterations" (linear over
    ``penalty_ramp_iterations``, the env's command ranges full from the start) or "performance": a progress
    p in [0, 1] rises by ``curriculum_step`` on every iteration whose rollout tracked well and survived
    (``curriculum_min_tracking``, ``curriculum_min_survival``); the penalty factor is
    ``start + (1 - start) p`` and the env widens its command ranges with p
    (``info["curriculum_progress"]``)."""
    curriculum_step: float = 0.005
    """performance curriculum: progress added per qualifying iteration (0.005: at least 200 iterations)."""
    curriculum_min_tracking: float = 0.6
    """performance curriculum: mean raw tracking_lin_vel (exp(-4 |dv|^2) in [0, 1]) over the rollout."""
    curriculum_min_survival: float = 0.97
    """performance curriculum: 1 - terminations per env over the rollout (0.97 at 24
    steps ~ episodes of 16 s)."""
    gate_mode: Schedule = "iterations"
    """`sts` switch gate: "iterations" (opens at ``gate_start_iteration``, the paper) or "performance" (opens
    at the first iteration >= ``gate_start_iteration`` with curriculum progress 1 and the teacher's mean
    terrain level >= ``gate_min_terrain_level``; then ramps over ``gate_ramp_iterations``)."""
    gate_min_terrain_level: float = 3.0
    """performance gate: teacher terrain level needed to open the gate."""

    def __post_init__(self):
        check_literals(self)
        if (self.unroll_length * self.num_envs) % self.num_minibatches:
            raise ValueError(
                f"unroll_length * num_envs = {self.unroll_length * self.num_envs} is not divisible by "
                f"num_minibatches = {self.num_minibatches}"
            )
        if not 0.0 <= self.max_student_ratio <= 1.0:
            raise ValueError(f"student ratio must lie in [0, 1], got {self.max_student_ratio}")

    @property
    def max_student_ratio(self) -> float:
        """lambda_max over the whole run."""
        return {"cts": self.cts_student_ratio, "baseline": 1.0}.get(self.method, self.student_ratio_max)

    @property
    def uses_teacher(self) -> bool:
        return self.method != "baseline"
