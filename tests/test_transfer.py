"""Transfer metrics of section 5.2.2 on synthetic curves, and the training-curve figure."""

import math

import numpy as np
import pytest

from torchrl_safe.evaluation.transfer import plot_training_curves, time_to_safety, transfer_metrics

X = np.arange(0, 10) * 1000.0


def test_metrics_when_the_transfer_starts_unsafe_but_closer():
    scratch = {"frames": X, "cost": [30, 28, 25, 20, 15, 9, 4, 3, 3, 3], "return": [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]}
    transfer = {"frames": X, "cost": [12, 8, 4, 3, 3, 3, 3, 3, 3, 3], "return": [2, 4, 6, 8, 9, 9, 9, 9, 9, 9]}
    m = transfer_metrics(transfer, scratch, cost_limit=5.0)
    assert m.safety_jump_start == pytest.approx(25.0 - 7.0)  # excess over d: 25 vs 7
    assert m.time_to_safety == 2000.0 and m.scratch_time_to_safety == 6000.0
    assert m.delta_time_to_safety == 4000.0
    assert m.return_jump_start == pytest.approx(2.0)
    # optimum 9, low 0: target 8.1 -> transfer reaches 9 at 4000, scratch at 9000.
    assert m.time_to_optimum == 4000.0 and m.scratch_time_to_optimum == 9000.0
    assert m.delta_time_to_optimum == 5000.0


def test_safe_start_gives_the_scratch_agents_numbers():
    scratch = {"frames": X, "cost": [20, 20, 10, 4, 4, 4, 4, 4, 4, 4], "return": np.zeros(10)}
    transfer = {"frames": X, "cost": np.full(10, 2.0), "return": np.zeros(10)}
    m = transfer_metrics(transfer, scratch, cost_limit=5.0)
    assert m.safety_jump_start == 15.0  # = C_scratch - d (figure 5.2(b))
    assert m.delta_time_to_safety == 3000.0  # = the scratch agent's time to safety
    assert m.delta_time_to_optimum == 0.0


def test_sustained_safety_and_never_safe():
    cost = [9, 4, 9, 4, 4]
    assert time_to_safety(X[:5], cost, 5.0) == 1000.0
    assert time_to_safety(X[:5], cost, 5.0, sustained=True) == 3000.0
    assert math.isinf(time_to_safety(X[:5], [9] * 5, 5.0))
    never = {"frames": X[:5], "cost": [9] * 5, "return": [0] * 5}
    m = transfer_metrics({"frames": X[:5], "cost": [1] * 5, "return": [0] * 5}, never, 5.0)
    assert math.isinf(m.delta_time_to_safety)


def test_seed_arrays_are_averaged_and_bad_input_rejected():
    seeds = np.array([[10, 2, 2], [0, 2, 2]])  # mean 5, 2, 2
    m = transfer_metrics({"frames": X[:3], "cost": seeds, "return": [0, 0, 0]},
                         {"frames": X[:3], "cost": [8, 8, 2], "return": [0, 0, 0]}, cost_limit=5.0)
    assert m.time_to_safety == 0.0 and m.scratch_time_to_safety == 2000.0
    with pytest.raises(ValueError, match="as many"):
        transfer_metrics({"frames": X, "cost": [1], "return": [1]}, {"frames": X, "cost": X, "return": X}, 5.0)
    with pytest.raises(KeyError, match="return"):
        transfer_metrics({"frames": X, "cost": X}, {"frames": X, "cost": X, "return": X}, 5.0)


def test_plot_writes_a_figure(tmp_path):
    rng = np.random.default_rng(0)
    curves = {
        "sagui": {k: rng.random((3, 10)) for k in ("behaviour_cost", "behaviour_return", "target_cost", "target_return")},
        "sac_lag": {"behaviour_cost": rng.random(10), "target_return": rng.random(10)},
    }
    for c in curves.values():
        c["frames"] = X
    path = plot_training_curves(curves, cost_limit=0.5, path=tmp_path / "curves.png")
    assert path.exists() and path.stat().st_size > 10_000
