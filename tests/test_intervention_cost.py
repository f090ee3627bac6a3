"""InterventionCost: the look-ahead switch's blocked proposals as a cost for the learner's copy only."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_safe.transforms import InterventionCost


def batch(n=6, m=1):
    intervened = torch.tensor([False, True, False, True, True, False])[:n, None]
    return TensorDict({"intervened": intervened, "observation": torch.randn(n, 3),
                       "next": {"cost": torch.rand(n, m), "reward": torch.randn(n, 1)}}, [n])


@pytest.mark.parametrize("m", [1, 3])
def test_adds_the_weight_to_every_cost_of_an_intervened_step_and_leaves_the_input(m):
    data = batch(m=m)
    before = data["next", "cost"].clone()
    out = InterventionCost(2.5)(data)
    expected = before + 2.5 * data["intervened"].float()
    assert torch.equal(out["next", "cost"], expected) and out["next", "cost"].shape == (6, m)
    assert torch.equal(data["next", "cost"], before)  # the caller's batch (e.g. the collector's) is unchanged
    assert out["next", "reward"] is data["next", "reward"] and out["observation"] is data["observation"]
    assert torch.equal(InterventionCost(0.0)(data)["next", "cost"], before)


def test_relabelled_batches_go_into_a_replay_buffer_once():
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), batch_size=6)
    data = batch()
    rb.extend(InterventionCost(1.0)(data))
    stored = rb[:6]
    assert torch.allclose(stored["next", "cost"], data["next", "cost"] + data["intervened"].float())
    with pytest.raises(RuntimeError, match="not an env transform"):  # a step's own td has no "next" to relabel
        InterventionCost(1.0)(TensorDict({"intervened": torch.ones(2, 1, dtype=torch.bool),
                                          "cost": torch.zeros(2, 1)}, [2]))


def test_bad_weight_and_missing_flag_are_refused():
    for bad in (-1.0, float("nan"), float("inf"), True, "1"):
        with pytest.raises(ValueError, match="weight="):
            InterventionCost(bad)
    with pytest.raises(KeyError, match="'intervened'"):
        InterventionCost(1.0)(batch().exclude("intervened"))
