import json
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_safe.envs import make_env
from torchrl_safe.evaluation import episode_metrics, format_metrics_table, plot_cost_distribution, run_episodes


def test_nan_cost_gives_nan_metrics_not_zero_violations():
    costs = torch.tensor([1.0, float("nan"), 2.0])
    m = episode_metrics([0.0, 0.0, 0.0], costs, [10, 10, 10], cost_limit=5.0, n_bootstrap=50)
    for key in ("expected_cost", "cost_rate", "violation_rate"):
        assert math.isnan(m[key]), key
    assert all(math.isnan(v) for v in m["cvar"].values())
    assert all(math.isnan(x) for x in m["intervals"]["violation_rate"])
    # an infinite cost is not a number either
    m = episode_metrics([0.0, 0.0], [1.0, float("inf")], [10, 10], cost_limit=5.0, n_bootstrap=0)
    assert math.isnan(m["violation_rate"]) and math.isnan(m["expected_cost"])


def test_two_constraints_are_reported_separately_with_per_constraint_limits():
    g = torch.Generator().manual_seed(0)
    c0 = torch.rand(400, generator=g) * 10  # violates d0 = 8 in 20 % of episodes
    c1 = torch.rand(400, generator=g) * 2  # never violates d1 = 5
    costs = torch.stack([c0, c1], -1)
    m = episode_metrics(torch.zeros(400), costs, torch.full((400,), 50), cost_limit=[8.0, 5.0],
                        alphas=(0.1, 1.0), n_bootstrap=200)
    assert m["num_constraints"] == 2 and m["cost_limit"] == [8.0, 5.0]
    assert m["expected_cost"] == pytest.approx([c0.double().mean().item(), c1.double().mean().item()])
    assert m["violation_rate"] == pytest.approx([(c0 > 8).double().mean().item(), 0.0])
    assert m["violation_rate_any"] == pytest.approx((c0 > 8).double().mean().item())
    assert m["cvar"]["1"] == pytest.approx(m["expected_cost"])
    assert m["cvar"]["0.1"][0] > m["cvar"]["0.1"][1]
    assert m["cost_rate"] == pytest.approx([x / 50 for x in m["expected_cost"]])
    # each constraint has its own interval around its own value
    for key in ("expected_cost", "violation_rate", "cvar_0.1"):
        ivs = m["intervals"][key]
        vals = m["cvar"]["0.1"] if key == "cvar_0.1" else m[key]
        assert len(ivs) == 2 and all(lo <= v <= hi for (lo, hi), v in zip(ivs, vals))
    # one constraint alone gives exactly what it gives in a one-constraint evaluation
    alone = episode_metrics(torch.zeros(400), c0, torch.full((400,), 50), 8.0, alphas=(0.1, 1.0), n_bootstrap=200)
    assert alone["expected_cost"] == pytest.approx(m["expected_cost"][0])
    assert alone["violation_rate"] == pytest.approx(m["violation_rate"][0])
    # a scalar limit applies to every constraint
    shared = episode_metrics(torch.zeros(400), costs, torch.full((400,), 50), 1.5, n_bootstrap=0)
    assert shared["cost_limit"] == [1.5, 1.5]
    assert shared["violation_rate"][1] == pytest.approx((c1 > 1.5).double().mean().item())
    table = format_metrics_table(m)
    assert "constraint 0" in table and "constraint 1" in table and "violation rate (any)" in table
    json.dumps(m)  # eval.json-ready
    with pytest.raises(ValueError, match="cost_limit has 3 entries but the costs have 2 constraint"):
        episode_metrics(torch.zeros(400), costs, torch.full((400,), 50), [1.0, 2.0, 3.0])


def test_nan_in_one_constraint_only_spoils_that_constraint():
    costs = torch.tensor([[1.0, float("nan")], [2.0, 0.0], [9.0, 0.0]])
    m = episode_metrics(torch.zeros(3), costs, [5, 5, 5], [5.0, 5.0], n_bootstrap=20)
    assert m["violation_rate"][0] == pytest.approx(1 / 3) and math.isnan(m["violation_rate"][1])
    assert math.isnan(m["expected_cost"][1]) and math.isnan(m["violation_rate_any"])


def test_one_constraint_output_format_is_unchanged():
    m = episode_metrics([1.0, 2.0], torch.tensor([[3.0], [4.0]]), [5, 5], 3.5, n_bootstrap=10)
    assert set(m) == {"expected_cost", "cvar", "expected_return", "cost_rate", "violation_rate", "episodes",
                      "cost_limit", "intervals"}
    assert isinstance(m["expected_cost"], float) and isinstance(m["cost_limit"], float)
    assert all(isinstance(v, float) for v in m["cvar"].values())
    assert all(len(v) == 2 and isinstance(v[0], float) for v in m["intervals"].values())
    assert m["violation_rate"] == 0.5


class _TwoCostEnv(EnvBase):
    """Episodes of ``horizon`` steps; per-step cost ``[1, 2 * world]`` (world-dependent), reward 1."""

    def __init__(self, n=3, horizon=4, nan_at=None):
        super().__init__(batch_size=[n])
        self.horizon, self.nan_at = horizon, nan_at
        self.observation_spec = Composite(observation=Unbounded(shape=(n, 1)), cost=Unbounded(shape=(n, 2)),
                                          shape=(n,))
        self.action_spec = Bounded(-1.0, 1.0, shape=(n, 1))
        self.reward_spec = Unbounded(shape=(n, 1))
        self.t = torch.zeros(n, dtype=torch.long)

    def _reset(self, td):
        mask = td.get("_reset", None) if td is not None else None
        mask = torch.ones(self.batch_size, dtype=torch.bool) if mask is None else mask.reshape(-1)
        self.t[mask] = 0
        return TensorDict(observation=self.t.float().unsqueeze(-1), cost=torch.zeros(*self.batch_size, 2),
                          batch_size=self.batch_size)

    def _step(self, td):
        self.t += 1
        n = self.batch_size[0]
        cost = torch.stack([torch.ones(n), 2.0 * torch.arange(n)], -1)
        if self.nan_at is not None:
            cost[self.nan_at] = float("nan")
        done = (self.t >= self.horizon).unsqueeze(-1)
        return TensorDict(observation=self.t.float().unsqueeze(-1), cost=cost, reward=torch.ones(n, 1), done=done,
                          terminated=done.clone(), truncated=torch.zeros_like(done), batch_size=self.batch_size)

    def _set_seed(self, seed):
        return seed


def _zero_policy(td):
    return td.set("action", torch.zeros(*td.batch_size, 1))


def test_run_episodes_keeps_one_sum_per_constraint():
    eps = run_episodes(_TwoCostEnv(n=3, horizon=4), _zero_policy, 6)
    assert eps.costs.shape == (6, 2) and eps.num_constraints == 2
    # round-robin order: worlds 0, 1, 2, 0, 1, 2
    assert eps.costs[:, 0].tolist() == [4.0] * 6
    assert eps.costs[:, 1].tolist() == [0.0, 8.0, 16.0] * 2
    assert eps.lengths.tolist() == [4] * 6
    m = episode_metrics(eps.returns, eps.costs, eps.lengths, [3.0, 10.0], n_bootstrap=0)
    assert m["violation_rate"] == pytest.approx([1.0, 1 / 3])
    # a spec'd [*B, 1] cost still gives the one-constraint [N] shape
    spy = run_episodes(make_env("spy_bimodal", batch_size=4, seed=0), _zero_policy, 8)
    assert spy.costs.shape == (8,) and spy.num_constraints == 1


def test_run_episodes_nan_cost_reaches_the_metrics_as_nan():
    eps = run_episodes(_TwoCostEnv(n=2, horizon=3, nan_at=1), _zero_policy, 4)
    assert torch.isnan(eps.costs[1::2]).all() and torch.isfinite(eps.costs[0::2]).all()
    m = episode_metrics(eps.returns, eps.costs, eps.lengths, 100.0, n_bootstrap=0)
    assert all(math.isnan(v) for v in m["violation_rate"]) and math.isnan(m["violation_rate_any"])


def test_run_episodes_names_a_missing_or_misshaped_cost():
    with pytest.raises(KeyError, match="no cost at \\('next', 'price'\\)"):
        run_episodes(_TwoCostEnv(), _zero_policy, 2, cost_key="price")
    from torchrl_safe.evaluation.rollout import _step_cost

    with pytest.raises(ValueError, match="has shape \\(3, 1, 2\\); expected \\[\\*B, M\\]"):
        _step_cost(TensorDict(cost=torch.zeros(3, 1, 2), batch_size=[3]), "cost", 3, _TwoCostEnv())


def test_evaluate_policy_writes_per_constraint_eval_json_and_figure(tmp_path):
    from torchrl_safe.training import evaluate_policy

    m = evaluate_policy(_TwoCostEnv(n=3, horizon=4), _zero_policy, 6, [3.0, 10.0], run_dir=tmp_path, alpha=0.5)
    saved = json.loads((tmp_path / "eval.json").read_text())
    assert saved["num_constraints"] == 2 and saved["violation_rate"] == pytest.approx([1.0, 1 / 3])
    assert saved["cvar"]["0.5"] == pytest.approx([4.0, 40 / 3]) and saved == json.loads(json.dumps(m))
    assert torch.load(tmp_path / "episodes.pt")["costs"].shape == (6, 2)
    assert (tmp_path / "cost_distribution.png").stat().st_size > 0
    one = plot_cost_distribution({"a": torch.rand(10), "b": torch.tensor([1.0, float("nan")])}, 0.5,
                                 tmp_path / "one.png")
    import matplotlib.image as mpimg

    # one row of (histogram, CDF) panels per constraint
    assert mpimg.imread(tmp_path / "cost_distribution.png").shape[0] > 1.8 * mpimg.imread(one).shape[0]
    with pytest.raises(ValueError, match="cost_limit has 3 entries for 2 constraint"):
        plot_cost_distribution(torch.rand(10, 2), [1.0, 2.0, 3.0], tmp_path / "bad.png")


def test_num_constraints_reads_the_cost_spec():
    from torchrl_safe.training.builders import num_constraints

    assert num_constraints(_TwoCostEnv(n=3)) == 2
    assert num_constraints(make_env("spy_bimodal", batch_size=3)) == 1

    class WrapperLike(_TwoCostEnv):  # SafetyGymnasiumWrapper's float64 [*B] cost
        def __init__(self):
            super().__init__(n=3)
            self.observation_spec = Composite(observation=Unbounded(shape=(3, 1)),
                                              cost=Unbounded(shape=(3,), dtype=torch.float64), shape=(3,))

    assert num_constraints(WrapperLike()) == 1
