"""Successive Teacher-Student PPO, laid out as brax's ``training/agents/ppo``: ``config`` (methods,
PPOConfig), ``losses`` (GAE, the PPO and L_rec losses), ``train`` (switch gate, curricula, TrainingState, the
jitted iteration).

Call sites use one name, ``from gaphl.rl import ppo`` then ``ppo.PPOConfig``, ``ppo.make_train_iteration``:
the public names of the three modules are re-exported here. The algorithm is described in
``gaphl.rl.ppo.train``.
"""

from gaphl.rl.ppo.config import METHODS, MirrorActionFn, MirrorObsFn, PPOConfig
from gaphl.rl.ppo.losses import (
                                 UpdateBatch,
                                 acting_mean,
                                 clipped_value_loss,
                                 gae,
                                 gaussian_entropy,
                                 gaussian_kl,
                                 gaussian_log_prob,
                                 mirror_loss,
                                 normalize_obs,
                                 ppo_loss,
                                 reconstruction_loss,
                                 surrogate_loss,
)
from gaphl.rl.ppo.train import (
                                 GATE_CLOSED,
                                 Rollout,
                                 TrainingState,
                                 adapt_learning_rate,
                                 curriculum_penalty_scale,
                                 curriculum_update,
                                 divergence_message,
                                 gate_update,
                                 init_training_state,
                                 kl_for_learning_rate,
                                 make_train_iteration,
                                 num_student_envs,
                                 num_teacher_only_envs,
                                 ppo_param_keys,
                                 student_mask,
                                 student_ratio,
)

__all__ = ["GATE_CLOSED", "METHODS", "MirrorActionFn", "MirrorObsFn", "PPOConfig", "Rollout", "TrainingState",
           "UpdateBatch", "acting_mean", "adapt_learning_rate", "clipped_value_loss",
           "curriculum_penalty_scale",
           "curriculum_update", "divergence_message", "gae", "gate_update", "gaussian_entropy", "gaussian_kl",
           "gaussian_log_prob", "init_training_state", "kl_for_learning_rate",
           "make_train_iteration", "mirror_loss", "normalize_obs",
           "num_student_envs", "num_teacher_only_envs", "ppo_loss", "ppo_param_keys", "reconstruction_loss",
           "student_mask", "student_ratio", "surrogate_loss"]
