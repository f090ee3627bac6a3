import os

import pytest
import torch

os.environ.setdefault("RL_WARNINGS", "False")
torch.set_num_threads(1)

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Overrides that make a recipe run in seconds: tiny networks, few frames and updates.
TINY = [
    "total_frames=300",
    "schedule.frames_per_batch=50",
    "schedule.updates_per_batch=4",
    "schedule.batch_size=32",
    "schedule.init_random_frames=50",
    "schedule.update_after=50",
    "schedule.log_every=50",
    "schedule.checkpoint_every=100",
    "eval_episodes=20",
    "env.eval_num_envs=10",
    "network.hidden_sizes=[8,8]",
]


@pytest.fixture
def tiny_overrides():
    return list(TINY)
