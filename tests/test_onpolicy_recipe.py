"""recipes/onpolicy.py end to end on tiny budgets: PPO-Lag and CPO on the Spy game and a navigation env."""

import csv
import json
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf, open_dict

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from recipes.onpolicy import run, validate_onpolicy_config  # noqa: E402
from torchrl_safe.modules import load_policy  # noqa: E402
from torchrl_safe.training import ConfigError  # noqa: E402
from torchrl_safe.training.schema import validate_known_keys  # noqa: E402
from tests import launch  # noqa: E402

torch.set_num_threads(1)  # the CI machine has 2 shared cores

SMALL = ["epochs=2", "steps_per_epoch=1500", "env.num_envs=6", "algo.hidden_sizes=[16,16]", "algo.train_v_iters=3",
         "eval_episodes=6", "logger.backend=csv"]
SPY = ["env=spy_unimodal", "env.eval_num_envs=6"]
NAV = ["env=static", "env.overrides.max_episode_steps=50", "env.eval_num_envs=3"]


def _cfg(*overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="onpolicy", overrides=list(overrides), return_hydra_config=True)
    choices = OmegaConf.to_container(cfg.hydra.runtime.choices)
    with open_dict(cfg):
        del cfg["hydra"]  # as under @hydra.main
    validate_known_keys(cfg, "onpolicy", choices=choices)
    validate_onpolicy_config(cfg)
    return cfg


def _rows(run_dir):
    with open(Path(run_dir) / "progress.csv") as f:
        return list(csv.DictReader(f))


def test_defaults_are_safety_starter_agents():
    cfg = _cfg("algo=ppo_lag")
    a = cfg.algo
    assert (a.clip_epsilon, a.pi_lr, a.train_pi_iters, a.vf_lr, a.train_v_iters) == (0.2, 3e-4, 80, 1e-3, 80)
    assert (a.gamma, a.lmbda, a.target_kl, a.penalty_init, a.penalty_lr) == (0.99, 0.97, 0.01, 1.0, 0.05)
    cfg = _cfg("algo=cpo")
    a = cfg.algo
    assert (a.damping, a.cg_iters, a.backtrack_coeff, a.backtrack_iters, a.target_kl) == (0.1, 10, 0.8, 10, 0.01)


def test_bad_settings_are_refused():
    with pytest.raises(ConfigError, match="steps_per_epoch"):
        _cfg("steps_per_epoch=1001", "env.num_envs=10")
    with pytest.raises(ConfigError, match="algo.target_kl"):
        _cfg("algo=cpo", "algo.target_kl=0.0")
    with pytest.raises(ConfigError, match="algo.multiplier"):
        _cfg("algo=ppo_lag", "algo.multiplier=exp")
    with pytest.raises(ConfigError, match="eval_exploration"):
        _cfg("eval_exploration=greedy")
    with pytest.raises(ConfigError, match="pi_lrr"):
        _cfg("algo=ppo_lag", "+algo.pi_lrr=0.1")


def test_ppo_lag_on_the_spy_game_raises_the_multiplier_and_resumes(tmp_path):
    # The initial policy spends ~44 per episode against d = 25: the multiplier must grow.
    cfg = _cfg("algo=ppo_lag", *SPY, *SMALL, "algo.train_pi_iters=5")
    metrics = run(cfg, tmp_path, progress=False)
    rows = _rows(tmp_path)
    assert [int(float(r["frames"])) for r in rows] == [1500, 3000]
    costs = [float(r["train/epoch_episode_cost"]) for r in rows]
    penalties = [float(r["train/penalty"]) for r in rows]
    assert costs[0] > 25.0 and 1.0 < penalties[0] < penalties[1]
    assert metrics["episodes"] == 6 and (tmp_path / "eval.json").exists()
    # resume: one more epoch, from the checkpoint (neither lost nor repeated)
    run(_cfg("algo=ppo_lag", *SPY, *SMALL, "algo.train_pi_iters=5", "epochs=3", "resume=true"), tmp_path,
        progress=False)
    rows = _rows(tmp_path)
    assert [int(float(r["frames"])) for r in rows] == [1500, 3000, 4500]
    assert float(rows[2]["train/penalty"]) > penalties[1]
    actor, spec = load_policy(tmp_path / "policy.pt")
    assert spec["kind"] == "gaussian"


def test_ppo_lag_on_a_navigation_env(tmp_path):
    cfg = _cfg("algo=ppo_lag", *NAV, *SMALL, "algo.train_pi_iters=5", "eval_exploration=random")
    metrics = run(cfg, tmp_path, progress=False)
    rows = _rows(tmp_path)
    assert len(rows) == 2 and float(rows[0]["train/epoch_episodes"]) == 30  # 6 worlds x 250 steps / 50
    assert all(float(r["train/kl"]) >= 0 for r in rows)
    assert json.loads((tmp_path / "eval.json").read_text())["episodes"] == 3 * 2 == metrics["episodes"]


@pytest.mark.parametrize("env", ["spy", "nav"])
def test_cpo_steps_stay_in_the_trust_region(tmp_path, env):
    cfg = _cfg("algo=cpo", *(SPY if env == "spy" else NAV), *SMALL)
    run(cfg, tmp_path, progress=False)
    rows = _rows(tmp_path)
    assert len(rows) == 2
    for r in rows:
        assert float(r["train/kl"]) <= 0.01 + 1e-6            # the line search's KL bound
        assert float(r["train/optim_case"]) in (0.0, 1.0, 2.0, 3.0, 4.0)
        assert int(float(r["train/backtrack_iters"])) >= -1
    if env == "spy":  # the initial policy violates d = 25: the gap c is positive and the step recovers
        assert float(rows[0]["train/c"]) > 0 and float(rows[0]["train/optim_case"]) in (0.0, 1.0)
    assert (tmp_path / "eval.json").exists() and (tmp_path / "checkpoint.pt").exists()


def test_resumed_run_is_the_uninterrupted_run(tmp_path):
    base = ["algo=ppo_lag", *SPY, *SMALL, "algo.train_pi_iters=3", "steps_per_epoch=600"]
    run(_cfg(*base, "epochs=2"), tmp_path / "straight", progress=False)
    run(_cfg(*base, "epochs=1"), tmp_path / "resumed", progress=False)
    run(_cfg(*base, "epochs=2", "resume=true"), tmp_path / "resumed", progress=False)
    a, b = _rows(tmp_path / "straight"), _rows(tmp_path / "resumed")
    assert a[-1] == b[-1]
    wa = torch.load(tmp_path / "straight" / "checkpoint.pt", weights_only=True)["loss"]
    wb = torch.load(tmp_path / "resumed" / "checkpoint.pt", weights_only=True)["loss"]
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)


def test_ppo_lag_takes_two_constraints_and_cpo_refuses_them(tmp_path):
    two = ["env=pointgoal2", "env.overrides.cost_per_source=true", "env.overrides.max_episode_steps=50",
           "env.eval_num_envs=3"]
    run(_cfg("algo=ppo_lag", *two, *SMALL, "algo.train_pi_iters=2", "steps_per_epoch=300", "epochs=1"), tmp_path,
        progress=False)
    row = _rows(tmp_path)[0]
    assert {"train/penalty_0", "train/penalty_1", "train/epoch_episode_cost_1"} <= set(row)
    assert json.loads((tmp_path / "eval.json").read_text())["num_constraints"] == 2
    with pytest.raises(ConfigError, match="one"):
        run(_cfg("algo=cpo", *two, *SMALL, "steps_per_epoch=300", "epochs=1"), tmp_path / "cpo", progress=False)


def test_command_line_run(tmp_path):
    cmd = [sys.executable, str(ROOT / "recipes" / "onpolicy.py"), "algo=cpo", *SPY, *SMALL, "steps_per_epoch=600",
           "epochs=1", "logger.backend=none", f"hydra.run.dir={tmp_path / 'run'}"]
    done = launch.run(cmd, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "expected cost EC" in done.stdout
    stored = json.loads((tmp_path / "run" / "settings.json").read_text())
    assert stored["recipe"] == "onpolicy" and stored["settings"]["algo.name"] == "cpo"


@pytest.mark.parametrize("algo", ["ppo_lag", "cpo"])
def test_nan_costs_stop_training_before_the_evaluation(tmp_path, monkeypatch, algo):
    from tests.nan_injection import inject
    from torchrl_safe.envs.spy import SpyEnv
    from torchrl_safe.training.guard import NonFiniteError

    monkeypatch.setattr(SpyEnv, "_step", SpyEnv._step)  # restored after the test
    inject(SpyEnv, after=150)  # batched steps: the second epoch (100 steps of 6 worlds each) turns NaN
    extra = ["algo.train_pi_iters=2"] if algo == "ppo_lag" else []
    cfg = _cfg(f"algo={algo}", *SPY, *SMALL, "steps_per_epoch=600", *extra)
    with pytest.raises(NonFiniteError, match="frame 1200"):
        run(cfg, tmp_path, progress=False)
    assert not (tmp_path / "eval.json").exists() and (tmp_path / "checkpoint.pt").exists()
