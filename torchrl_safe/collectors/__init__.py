"""Collector components: the guide/student switch policy and mixture replay (SaGui, section 5.3.3)."""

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
