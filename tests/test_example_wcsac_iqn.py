"""examples/wcsac_iqn_torchrl.py: WCSAC-IQN from torchrl building blocks trains for a few hundred frames."""

import importlib.util
import math
from pathlib import Path

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "wcsac_iqn_torchrl.py"


def _load():
    spec = importlib.util.spec_from_file_location("wcsac_iqn_torchrl", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_example_trains_wcsac_iqn_with_torchrl_blocks():
    source = EXAMPLE.read_text()
    assert "torchrl_safe.training" not in source and "build_tanh_normal_actor" not in source  # no library builder
    summary = _load().main(["--frames", "400", "--init-random-frames", "100", "--frames-per-batch", "100",
                            "--updates-per-batch", "5", "--batch-size", "32", "--hidden", "16", "16"])
    assert summary["frames"] == 400 and summary["episodes"] >= 1
    assert summary["losses_finite"]
    for key in ("loss_actor", "loss_qvalue", "loss_cost", "loss_entropy", "loss_safety"):
        assert math.isfinite(summary["losses"][key]), key
    # the cost critic learned and SoftUpdate moved its target, by less than the online network (tau = 0.005)
    assert summary["cost_critic_moved"] > 0
    assert 0 < summary["cost_target_moved"] < summary["cost_critic_moved"]
