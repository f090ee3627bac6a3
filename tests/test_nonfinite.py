"""Training stops at the first non-finite loss, gradient or weight, naming the step (issue 11, item 2)."""

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict

from tests.conftest import TINY
from tests.nan_injection import inject
from torchrl_safe.training.guard import FiniteGuard, NonFiniteError

ROOT = Path(__file__).resolve().parents[1]


def _run(recipe, *overrides, after=200):
    env = {**os.environ, "NAN_AFTER_STEPS": str(after), "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, str(ROOT / "tests" / "nan_injection.py"), str(ROOT / "recipes" / recipe),
                           *overrides], capture_output=True, text=True, timeout=300, env=env)


def test_wcsac_stops_at_the_first_nan_update_and_writes_no_eval(tmp_path):
    # NaN costs from env step 200 on; checkpoints every 100 frames; updates from frame 50.
    proc = _run("wcsac.py", *TINY, f"hydra.run.dir={tmp_path}", after=200)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 1, out[-3000:]
    msg = re.search(r"Training failed: Training stopped at frame (\d+), update (\d+): non-finite loss \((.*)\)", out)
    assert msg, out[-3000:]
    frames, update = int(msg.group(1)), int(msg.group(2))
    # the first batch holding a NaN cost is the one ending at frame 250; 4 updates per batch from frame 50
    assert frames == 250 and update == (250 - 50) // 50 * 4 + 1
    assert "loss_cost" in msg.group(3) or "loss_safety" in msg.group(3)
    assert f"last good checkpoint is {tmp_path / 'checkpoint.pt'}" in out
    assert not (tmp_path / "eval.json").exists() and not (tmp_path / "policy.pt").exists()
    # the checkpoint left behind is the good one from frame 200, before the NaN reached an update
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert state["frames"] == 200
    assert all(torch.isfinite(v).all() for v in state["loss"].values() if v.is_floating_point())


def test_cem_stops_at_the_first_nan_epoch(tmp_path):
    proc = _run("cem.py", "env=basicnav", "algo=cem", "epochs=4", "horizon=60", "num_trajectories=3",
                "algo.k=4", "algo.policy_hidden=[8]", "algo.value_hidden=[8]", "algo.value_steps=2",
                "algo.value_batch_size=64", "algo.max_inner_steps=2", "final_trajectories=2",
                "checkpoint_every=1", f"hydra.run.dir={tmp_path}", after=2 * 60)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 1, out[-3000:]
    assert re.search(r"Training stopped at frame 540, epoch 3: non-finite .*episode_cost=nan", out), out[-3000:]
    assert f"last good checkpoint is {tmp_path / 'checkpoint.pt'}" in out
    assert not (tmp_path / "final.json").exists() and not (tmp_path / "policy.pt").exists()


def _load(name):
    spec = importlib.util.spec_from_file_location(f"{name}_recipe", ROOT / "recipes" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_sagui_student_stops_at_the_first_nan_update(tmp_path, monkeypatch):
    from torchrl_safe.envs.spy import SpyEnv

    recipe = _load("sagui")
    small = ["env=spy_unimodal", "guide_training.env=spy_unimodal", "schedule.frames_per_batch=100",
             "schedule.updates_per_batch=2", "schedule.batch_size=16", "schedule.update_after=100",
             "schedule.init_random_frames=100", "schedule.checkpoint_every=100", "network.hidden_sizes=[8]",
             "env.eval_num_envs=2", "guide_training.auxiliary_reward=none", "guide_training.total_frames=200",
             "guide_training.epoch_frames=100", "guide_training.cost_limit=1000", "guide_training.eval_episodes=2",
             "guide_training.certify_episodes=2", "total_frames=400", "epoch_frames=200", "test_episodes=0",
             "eval_episodes=2", "sampling=student_only", "reg=none",
             "guide_check=false"]  # the injection counts the student's env steps (a guide check would step first)
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("sagui", overrides=["stage=all", *small])
    recipe.train_guide(cfg, tmp_path / "guide")
    monkeypatch.setattr(SpyEnv, "_step", SpyEnv._step)  # undone after the test
    inject(SpyEnv, 250)  # student steps only (the env is built after this line); eval worlds are not stepped yet
    with pytest.raises(NonFiniteError, match=r"Training stopped at frame 300, update 5: non-finite loss"):
        recipe.train_student(cfg, tmp_path / "guide", tmp_path / "student")
    assert not (tmp_path / "student" / "eval.json").exists()


class _Net(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = torch.nn.Linear(2, 1)


def test_guard_names_the_gradient_and_the_weight():
    net = _Net()
    guard = FiniteGuard(net)
    net.lin.weight.grad = torch.tensor([[1.0, float("inf")]])
    net.lin.bias.grad = torch.zeros(1)
    with pytest.raises(NonFiniteError, match=r"frame 7, update 3: non-finite gradient of lin.weight"):
        guard.check_gradients(7, 3)
    with torch.no_grad():
        net.lin.bias.fill_(float("nan"))
    with pytest.raises(NonFiniteError, match=r"non-finite weight lin.bias. No checkpoint was written"):
        guard.check_weights(7, 3)
    losses = TensorDict({"loss_a": torch.tensor(1.0), "loss_b": torch.tensor(float("nan"))}, [])
    with pytest.raises(NonFiniteError, match=r"non-finite loss \(loss_b=nan\)"):
        guard.check_loss(losses["loss_a"] + losses["loss_b"], losses, 5, 1)


def test_a_stale_checkpoint_is_not_named_as_the_last_good_one(tmp_path):
    (tmp_path / "checkpoint.pt").write_bytes(b"from an older run")
    proc = _run("wcsac.py", *TINY, f"hydra.run.dir={tmp_path}", after=60)  # NaN before the first checkpoint (100)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 1, out[-3000:]
    assert re.search(r"Training stopped at frame 100, update \d+: non-finite loss .*No checkpoint was written", out)
    assert (tmp_path / "checkpoint.pt").read_bytes() == b"from an older run"


def test_a_target_entropy_still_to_be_resolved_is_not_a_nonfinite_weight():
    """``target_entropy="auto"`` with an actor without a spec is NaN until the first forward (the sentinel the
    loss documents); a checkpoint before the first update must not stop training for it, while a NaN that
    training puts into a parameter still does."""
    from tests.test_loss_contract import make_data
    from tests.test_loss_contract_api import functional_actor_free, make_critic
    from torchrl.modules import MLP, ValueOperator

    from torchrl_safe.objectives import WCSACLoss

    q = ValueOperator(MLP(in_features=6, out_features=1, num_cells=[8]), in_keys=["observation", "action"])
    loss = WCSACLoss(functional_actor_free(), q, make_critic("expected"), cost_limit=0.3)
    assert loss.target_entropy.isnan()
    guard = FiniteGuard(loss)
    guard.check_weights(0, 0)  # before any update: the checkpoint's weights are fine
    loss(make_data())
    guard.check_weights(10, 1)
    with torch.no_grad():
        next(loss.parameters()).fill_(float("nan"))
    with pytest.raises(NonFiniteError, match="non-finite weight"):
        guard.check_weights(20, 2)
