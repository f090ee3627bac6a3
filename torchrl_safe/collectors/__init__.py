"""Collector components: the guide/student switch policy, mixture replay (SaGui, section 5.3.3) and the record of
the behaviour policy's training episodes."""

from torchrl_safe.collectors.episode_tap import EpisodeTap
from torchrl_safe.collectors.log_prob import tanh_normal_log_prob, tanh_normal_sample
from torchrl_safe.collectors.mixture_replay import MixtureReplay
from torchrl_safe.collectors.switch_policy import (
    MODES,
    RETURN_CONTROL,
    GuideStudentPolicy,
    MappedGuide,
    add_switch_state,
    switch_state_primer,
)

__all__ = [
    "EpisodeTap",
    "GuideStudentPolicy",
    "MODES",
    "MappedGuide",
    "RETURN_CONTROL",
    "MixtureReplay",
    "add_switch_state",
    "switch_state_primer",
    "tanh_normal_log_prob",
    "tanh_normal_sample",
]
