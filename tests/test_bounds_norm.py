"""Input normalisation from observation bounds (issue 13): the transform, folding, and the recipe's use of it."""

import json
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import TransformedEnv

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from recipes.cem import raw_input_actor  # noqa: E402
from tests.test_cem_recipe import _cfg, run_exploration  # noqa: E402
from torchrl_safe.envs import make_env  # noqa: E402
from torchrl_safe.modules import build_gaussian_actor, load_policy  # noqa: E402
from torchrl_safe.transforms import ObservationBoundsNorm  # noqa: E402

torch.set_num_threads(1)


def test_bounds_map_onto_unit_box_and_particles_stay_raw():
    env = TransformedEnv(make_env("mountaincar", batch_size=2, seed=0),
                         ObservationBoundsNorm.from_env(make_env("mountaincar", batch_size=2, seed=0)))
    norm = env.transform
    corners = TensorDict(observation=torch.tensor([[-1.2, -0.07], [0.6, 0.07]]), batch_size=[2])
    assert torch.allclose(norm._call(corners)["observation_norm"], torch.tensor([[-1.0, -1.0], [1.0, 1.0]]))
    td = env.rollout(30)
    # the velocity, 0.07 wide in env units, spans a comparable range to the position once normalised
    assert td["observation_norm"].abs().max() <= 1.0 + 1e-6
    assert torch.allclose(td["observation_norm"], (td["observation"] - norm.loc) / norm.scale)
    assert "observation" in td.keys() and td["observation"][..., 1].abs().max() <= 0.07  # env units kept


def test_infinite_bounds_pass_unchanged():
    assert ObservationBoundsNorm.from_env(make_env("cartpole", batch_size=1, seed=0)).is_identity
    norm = ObservationBoundsNorm(torch.tensor([0.0, -float("inf")]), torch.tensor([2.0, float("inf")]))
    out = norm._call(TensorDict(observation=torch.tensor([[2.0, 5.0]]), batch_size=[1]))["observation_norm"]
    assert out.tolist() == [[1.0, 5.0]]
    # an Unbounded spec reports +-float32 max, whose width overflows: also no normalisation
    spec = Composite(observation=Unbounded(shape=(1, 3)), shape=(1,))
    env = type("E", (), {"observation_spec": spec})()
    assert ObservationBoundsNorm.from_env(env).is_identity
    spec = Composite(observation=Bounded(-2.0, 2.0, shape=(1, 3)), shape=(1,))
    assert ObservationBoundsNorm.from_env(type("E", (), {"observation_spec": spec})()).scale.tolist() == [2.0] * 3


def test_folded_policy_reads_raw_observations():
    torch.manual_seed(0)
    base = make_env("mountaincar", batch_size=4, seed=0)
    norm = ObservationBoundsNorm.from_env(base)
    net = dict(observation_dim=2, action_dim=1, hidden_sizes=[8, 8], zero_init_mean=False)
    actor = build_gaussian_actor(**net, in_key="observation_norm")
    td = TransformedEnv(base, norm).rollout(10)
    plain = raw_input_actor(actor, build_gaussian_actor, net, norm)
    assert plain.in_keys == ["observation"]
    assert torch.allclose(actor.get_dist(td).mean, plain.get_dist(td.exclude("observation_norm")).mean, atol=1e-6)


def test_recipe_normalises_inputs_not_particles(tmp_path):
    entropy = {}
    for particles in (False, True):
        cfg = _cfg("env=mountaincar", "algo=cem", "num_trajectories=3", "horizon=30", "epochs=1",
                   "algo.policy_hidden=[8]", "algo.value_steps=1", "logger.backend=none",
                   f"algo.normalize_particles={str(particles).lower()}")
        run_exploration(cfg, tmp_path / str(particles))
        entropy[particles] = json.loads((tmp_path / str(particles) / "history.json").read_text())[0]["entropy"]
        actor, spec = load_policy(tmp_path / str(particles) / "policy.pt")
        assert actor.in_keys == ["observation"] and spec["metadata"]["input_normalization"]
    # the first epoch's batch is the same for both (zero-initialised mean, same seed); in env units
    # (the default) the velocity axis is 0.07 wide, so the k-NN entropy is lower than in normalised
    # units (-log(0.9 * 0.07) = 2.8 nats for an affine map)
    assert entropy[True] - entropy[False] > 1.5


@pytest.mark.parametrize("setting", ["algo.cost_units=total", "algo.trust_region=halve", "algo.cost_estimate=mc",
                                     "algo.normalize_inputs=maybe"])
def test_new_cem_settings_are_validated(setting):
    from torchrl_safe.training import ConfigError

    with pytest.raises(ConfigError, match=setting.split("=")[0]):
        _cfg("env=mountaincar", "algo=cem", setting)
