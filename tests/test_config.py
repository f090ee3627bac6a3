import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from torchrl_safe.training import ConfigError, validate_wcsac_config
from tests import launch

CONF = str(Path(__file__).resolve().parents[1] / "conf")
REPO = Path(__file__).resolve().parents[1]


def _cfg(*overrides):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose(config_name="wcsac", overrides=list(overrides))


def test_defaults_are_valid():
    cfg = _cfg()
    validate_wcsac_config(cfg)
    assert cfg.env.name == "spy_unimodal" and cfg.network.hidden_sizes == [16, 16]
    assert cfg.algo.name == "sac_lag" and cfg.critic.name == "expected" and cfg.alpha == 1.0


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["env.name=moonbase"], "env.name='moonbase' is not allowed; allowed: "),
        (["critic.name=quantum"], "critic.name='quantum' is not allowed; allowed: expected, gaussian, iqn"),
        (["algo.name=ppo"], "algo.name='ppo' is not allowed; allowed: sac_lag, sac"),
        (["alpha=0.0"], r"alpha=0.0 is not allowed: it must lie in \(0.0, 1.0\]"),
        (["alpha=1.5"], r"alpha=1.5 is not allowed: it must lie in \(0.0, 1.0\]"),
        (["cost_limit=-1"], r"cost_limit=-1 is not allowed: it must lie in \[0.0, 1e\+09\]"),
        (["total_frames=100", "schedule.update_after=500"], "The schedule never updates"),
        (["schedule.batch_size=512", "schedule.buffer_size=100"], "schedule.batch_size=512 is not allowed"),
        (["env.num_envs=3"], "schedule.frames_per_batch=100 is not allowed: it must be a multiple of env.num_envs=3"),
        (["network.hidden_sizes=[16,0]"], "network.hidden_sizes=.* is not allowed"),
        (["algo=sac", "alpha=0.5"], "alpha=0.5 is not allowed with algo=sac"),
        (["logger.backend=paper"], "logger.backend='paper' is not allowed"),
        (["threads=0"], r"threads=0 is not allowed: it must lie in \[1, inf\]"),
    ],
)
def test_bad_settings_are_named(overrides, message):
    with pytest.raises(ConfigError, match=message):
        validate_wcsac_config(_cfg(*overrides))


def test_recipe_fails_before_training(tmp_path):
    proc = launch.run(
        [sys.executable, str(REPO / "recipes" / "wcsac.py"), "alpha=2", f"hydra.run.dir={tmp_path}"],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode != 0
    assert "alpha=2 is not allowed" in proc.stderr + proc.stdout
    assert not (tmp_path / "checkpoint.pt").exists() and not (tmp_path / "progress.csv").exists()


def test_env_configs_set_their_network_and_schedule_defaults():
    # Env configs come after network/schedule in every recipe's defaults, so their sizes win.
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        sagui = compose(config_name="sagui")
        wcsac = compose(config_name="wcsac", overrides=["env=sagui_static"])
    for cfg in (sagui, wcsac):
        assert cfg.network.hidden_sizes == [32, 32] and cfg.schedule.batch_size == 32  # Table 5.1, Static
    assert _cfg("env=pointgoal").network.hidden_sizes == [256, 256]


def test_safety_weight_settings_in_the_critic_node_take_effect():
    from torchrl_safe.training import build_actor, build_env, build_loss

    cfg = _cfg("+critic.fixed_safety_weight=true", "+critic.init_safety_weight=2.0")
    env = build_env(cfg.env, seed=0)
    actor, _ = build_actor(env, cfg.network)
    loss, _ = build_loss(cfg, env, actor)
    assert loss.safety_weight.item() == 2.0 and "raw_safety_weight" not in dict(loss.named_parameters())
