"""End to end: recipes/cem.py's pipeline on tiny budgets (config -> train -> policy file -> heat map)."""

import csv
import json
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from recipes.cem import build_sac_lag, finish_sac_lag, resolve_config, run_exploration  # noqa: E402
from torchrl_safe.envs import make_env  # noqa: E402
from torchrl_safe.exploration import coverage, density_view  # noqa: E402
from torchrl_safe.modules import load_policy  # noqa: E402
from torchrl_safe.training import ConfigError  # noqa: E402

torch.set_num_threads(1)  # the CI machine has 2 shared cores


def _cfg(*overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return resolve_config(compose(config_name="cem", overrides=list(overrides)))


def test_table_6_1_defaults_fill_nulls():
    cfg = _cfg("env=basicnav", "algo=cem")
    assert (cfg["epochs"], cfg["algo"]["k"], cfg["algo"]["kl_threshold"], cfg["algo"]["lr_policy"]) == (200, 50, 1.0, 1e-5)
    assert cfg["horizon"] == 1200 and cfg["cost_limit"] == 10.0 and cfg["algo"]["particle_key"] == "agent_pos"
    cfg = _cfg("env=mountaincar", "algo=mepol")
    assert (cfg["epochs"], cfg["algo"]["k"], cfg["algo"]["kl_threshold"], cfg["horizon"]) == (300, 4, 0.5, 400)
    cfg = _cfg("env=basicnav", "algo=sac_lag_rf")  # Table 6.2 overrides the shared network / schedule groups
    assert cfg["network"]["hidden_sizes"] == [32, 32] and cfg["schedule"]["batch_size"] == 32
    assert cfg["algo"]["init_entropy_weight"] == 0.2 and cfg["total_frames"] == 200 * 1200
    with pytest.raises(ConfigError, match="algo.kl_threshold"):
        _cfg("algo.kl_threshold=-1")


def test_cem_run_resume_and_guide_file(tmp_path):
    base = ["env=basicnav", "algo=cem", "num_trajectories=3", "horizon=60", "algo.policy_hidden=[16,16]",
            "algo.k=5", "algo.value_steps=2", "logger.backend=none", "checkpoint_every=1"]
    final = run_exploration(_cfg(*base, "epochs=2"), tmp_path)
    assert final["epochs"] == 2 and final["frames"] == 2 * 3 * 60
    final = run_exploration(_cfg(*base, "epochs=3", "resume=true"), tmp_path)
    assert final["epochs"] == 3
    with open(tmp_path / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(float(r["epoch"])) for r in rows] == [1, 2, 3]  # resumed, neither lost nor repeated
    assert {"entropy", "episode_cost", "safety_weight", "kl"} <= set(rows[0])
    assert (tmp_path / "state_density.png").stat().st_size > 0
    stored = json.loads((tmp_path / "final.json").read_text())
    assert 0.0 <= stored["safe_coverage"] <= 1.0
    actor, spec = load_policy(tmp_path / "policy.pt")
    assert spec["kind"] == "gaussian" and spec["observation_keys"] == ["observation"]
    td = make_env("basicnav", batch_size=2).reset()
    assert actor(td)["action"].shape == (2, 2)


def test_sac_lag_ir_runs(tmp_path):
    cfg = _cfg("env=basicnav", "algo=sac_lag_ir", "epochs=2", "horizon=100", "num_trajectories=2",
               "schedule.init_random_frames=100", "schedule.update_after=100", "schedule.updates_per_batch=5",
               "schedule.checkpoint_every=0", "algo.eval_every_epochs=1", "logger.backend=none")
    final = run_exploration(cfg, tmp_path)
    assert final["frames"] == 200
    _, spec = load_policy(tmp_path / "policy.pt")
    assert spec["kind"] == "tanh_normal" and spec["metadata"]["algo"] == "sac_lag_ir"
    with open(tmp_path / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    assert any(r.get("eval/entropy") not in (None, "", "nan") for r in rows)


def test_sac_lag_ir_batch_source_scores_sampled_batches_in_env_units(tmp_path):
    """algo.intrinsic_source=batch (Seo et al.'s form): the env stores r = 0 and the raw states; every sampled batch
    gets ln(1 + its k-th nearest other row), computed in env units although the actor reads MountainCar's
    observation normalised in place."""
    cfg = _cfg("env=mountaincar", "algo=sac_lag_ir", "algo.intrinsic_source=batch", "algo.intrinsic_k=3",
               "epochs=2", "horizon=50", "num_trajectories=2", "network.hidden_sizes=[8]",
               "schedule.frames_per_batch=50", "schedule.updates_per_batch=2", "schedule.batch_size=16",
               "schedule.init_random_frames=50", "schedule.update_after=50", "schedule.checkpoint_every=0",
               "algo.eval_every_epochs=1", "logger.backend=none")
    run = build_sac_lag(cfg, tmp_path)
    run["trainer"].train()
    assert finish_sac_lag(run)["frames"] == 100
    replay = run["trainer"].replay
    stored = replay._storage[:len(replay)]
    assert torch.equal(stored["next", "reward"], torch.zeros_like(stored["next", "reward"]))
    loc, scale = run["norm"].loc_scale()
    raw = stored["next", "knn_state"]
    assert torch.allclose(loc + scale * stored["next", "observation"], raw, atol=1e-5)
    assert raw[:, 1].abs().max() <= 0.07 + 1e-6 < stored["next", "observation"][:, 1].abs().max()
    batch = replay.sample()
    x = batch["next", "knn_state"]
    kth = torch.cdist(x, x).sort(-1).values[:, 3]  # column 0: the row itself
    assert torch.allclose(batch["next", "reward"].squeeze(-1), torch.log1p(kth), atol=1e-5)
    assert (batch["next", "reward"] > 0).any()


def test_coverage_counts_safe_cells_and_unsafe_visits():
    env = make_env("basicnav", batch_size=1)
    view = density_view(env)
    corner = torch.full((100, 2), -0.99)
    c = coverage(corner, view, bins=10)
    assert c["unsafe_fraction"] == 0.0 and 0 < c["safe_coverage"] < 0.02
    centre = torch.zeros(10, 2)
    assert coverage(centre, view, bins=10)["unsafe_fraction"] == 1.0
    grid = torch.stack(torch.meshgrid(torch.linspace(-0.95, 0.95, 20), torch.linspace(-0.95, 0.95, 20),
                                      indexing="ij"), -1).reshape(-1, 2)
    assert coverage(grid, view, bins=10)["safe_coverage"] == 1.0
