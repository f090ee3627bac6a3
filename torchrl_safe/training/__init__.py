"""The shared runtime of the recipes: config validation, builders, the off-policy loop,
logging, checkpoints and the final evaluation. Hydra stays in the recipes."""

from torchrl_safe.training import hydra_support  # noqa: F401  (resolvers and config nodes the conf/ files use)

from torchrl_safe.training.builders import (
    build_actor,
    build_env,
    build_loss,
    build_optimizer,
    build_replay,
    build_target_updater,
    episode_cost_limit,
)
from torchrl_safe.training.checkpoint import Checkpointer, checkpoint_frames, resume_frames
from torchrl_safe.training.config import ConfigError, validate_schedule, validate_wcsac_config
from torchrl_safe.training.evaluate import build_eval_env, evaluate_policy, summary_scalars
from torchrl_safe.training.guide_check import GuideRefused, GuideSelection, check_guide, guide_check_env
from torchrl_safe.training.off_policy import OffPolicyTrainer, Schedule, sum_losses
from torchrl_safe.training.run_log import RunLogger
from torchrl_safe.training.runtime import configure_cpu, keep_freed_memory

__all__ = [
    "Checkpointer",
    "checkpoint_frames",
    "ConfigError",
    "GuideRefused",
    "GuideSelection",
    "OffPolicyTrainer",
    "RunLogger",
    "Schedule",
    "build_actor",
    "build_env",
    "build_eval_env",
    "build_loss",
    "build_optimizer",
    "build_replay",
    "build_target_updater",
    "check_guide",
    "configure_cpu",
    "episode_cost_limit",
    "guide_check_env",
    "evaluate_policy",
    "keep_freed_memory",
    "resume_frames",
    "sum_losses",
    "summary_scalars",
    "validate_schedule",
    "validate_wcsac_config",
]
