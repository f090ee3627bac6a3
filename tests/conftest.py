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


def load_script(relative_path: str, module_name: str):
    """Import a script of the checkout (a recipe, a benchmark) as a module, e.g. ``load_script("recipes/sagui.py", ..)``."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(module_name, os.path.join(REPO, relative_path))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def csv_rows(path) -> list[dict]:
    """The rows of a ``progress.csv`` (strings, as written)."""
    import csv

    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def group_run_dirs(root) -> dict:
    """``{seed: directory}`` of a ``seeds=[...]`` launch in ``root``, read from each run's ``.hydra/config.yaml``."""
    from pathlib import Path

    from omegaconf import OmegaConf

    return {int(OmegaConf.load(c).seed): c.parent.parent for c in Path(root).glob("*/.hydra/config.yaml")}
