"""What a recipe pays before its first step: importing the library must not pull in plotting (matplotlib's pyplot
costs about a second of every recipe's and every test subprocess's start-up); figures import it when they draw."""

import subprocess
import sys

PACKAGES = ["torchrl_safe", "torchrl_safe.training", "torchrl_safe.evaluation", "torchrl_safe.envs",
            "torchrl_safe.objectives", "torchrl_safe.exploration", "torchrl_safe.collectors",
            "torchrl_safe.transforms", "torchrl_safe.modules", "torchrl_safe.estimators"]


def test_importing_the_library_does_not_import_matplotlib():
    code = f"import sys\nfor m in {PACKAGES!r}: __import__(m)\nprint(sorted(m for m in sys.modules if m.startswith('matplotlib')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "[]", out.stdout[-500:]


def test_a_figure_still_draws(tmp_path):
    import torch

    from torchrl_safe.evaluation import plot_cost_distribution

    path = plot_cost_distribution({"a": torch.tensor([0.0, 1.0, 3.0])}, 2.0, tmp_path / "f.png", alpha=0.5)
    assert path.stat().st_size > 1000
