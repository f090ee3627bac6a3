"""MixtureReplay: routing by guide_acted, the exact batch split, readiness."""

import pytest
import torch
from tensordict import TensorDict

from torchrl_safe.collectors import MixtureReplay


def batch(guide_mask):
    n = len(guide_mask)
    return TensorDict(
        {"guide_acted": torch.tensor(guide_mask).reshape(n, 1), "x": torch.arange(n, dtype=torch.float32).reshape(n, 1)},
        [n],
    )


def test_routing_and_exact_split():
    replay = MixtureReplay(capacity=1000)
    assert replay.extend(batch([True] * 40 + [False] * 60)) == (60, 40)
    assert len(replay.student) == 60 and len(replay.guide) == 40
    for _ in range(20):
        sample = replay.sample(32)
        assert sample.shape == (32,)
        assert int(sample["guide_acted"].sum()) == 8  # 24 student + 8 guide, every batch
        assert not sample["guide_acted"][:24].any()
    assert replay.split_counts(256) == (192, 64)
    sample = MixtureReplay(100, student_fraction=0.5).split_counts(7)
    assert sample == (4, 3)


def test_batched_collector_shapes_are_flattened():
    replay = MixtureReplay(capacity=100)
    td = TensorDict({"guide_acted": torch.tensor([[[True], [False], [False]], [[False], [True], [True]]])}, [2, 3])
    assert replay.extend(td) == (3, 3)


def test_require_both_waits_for_a_batch_in_both_buffers():
    replay = MixtureReplay(capacity=100, require_both=True)  # the published code's rule
    replay.extend(batch([False] * 50))
    assert not replay.ready(32)
    with pytest.raises(RuntimeError, match="guide buffer is empty"):
        replay.sample(32)
    replay.extend(batch([True] * 31))
    assert not replay.ready(32)
    replay.extend(batch([True]))
    assert replay.ready(32)


def test_bad_settings():
    with pytest.raises(ValueError, match="student_fraction=1.5"):
        MixtureReplay(10, student_fraction=1.5)
    with pytest.raises(KeyError, match="guide_acted"):
        MixtureReplay(10).extend(TensorDict({"x": torch.zeros(3)}, [3]))


def test_default_batch_size_and_state_round_trip():
    replay = MixtureReplay(capacity=100, batch_size=8)
    replay.extend(batch([True] * 10 + [False] * 10))
    assert replay.ready() and replay.sample().shape == (8,)
    copy = MixtureReplay(capacity=100, batch_size=8)
    copy.load_state_dict(replay.state_dict())
    assert len(copy.student) == 10 and len(copy.guide) == 10
    with pytest.raises(ValueError, match="batch_size"):
        MixtureReplay(10).sample()


def test_by_default_updates_never_stall_on_an_empty_buffer():
    # A student that pays no cost never hands control to the guide: its buffer stays empty.
    replay = MixtureReplay(capacity=100, batch_size=16)
    replay.extend(batch([False] * 20))
    assert replay.ready()
    assert replay.sample().shape == (16,) and not replay.sample()["guide_acted"].any()
    # until both hold a batch the two are sampled as one buffer: rows in proportion to their sizes
    replay.extend(batch([True] * 4))  # 20 student, 4 guide: 16 * 4 / 24 = 2.67 -> 3 guide rows
    assert replay.sample_counts() == (13, 3)
    assert int(replay.sample()["guide_acted"].sum()) == 3
    replay.extend(batch([True] * 11))  # 15 guide rows < 16: still proportional (16 * 15 / 35 -> 7)
    assert replay.sample_counts() == (9, 7)
    replay.extend(batch([True]))  # both hold a batch: the exact 12 + 4 split from now on
    assert replay.sample_counts() == (12, 4)
    assert int(replay.sample()["guide_acted"].sum()) == 4
    replay.extend(batch([True] * 60))  # whatever the sizes
    assert int(replay.sample()["guide_acted"].sum()) == 4
    lone_guide = MixtureReplay(capacity=100, batch_size=8)
    lone_guide.extend(batch([True] * 8))
    assert lone_guide.ready() and lone_guide.sample()["guide_acted"].all()


@pytest.mark.parametrize("guide_rows", [3, 40])  # the proportional split while the guide buffer is short; exact
def test_sample_columns_are_the_rows_sample_draws(guide_rows):
    """The vectorized group's direct read draws the same indices from the same stream as ``sample``."""
    replay = MixtureReplay(capacity=1000, batch_size=32)
    replay.extend(batch([True] * guide_rows + [False] * 60))
    g = torch.Generator().manual_seed(3)
    replay.set_rng(g)
    for _ in range(3):
        state = g.get_state()
        x, acted = replay.sample_columns(["x", "guide_acted"])
        after = g.get_state()
        g.set_state(state)
        sample = replay.sample()
        assert torch.equal(g.get_state(), after)  # the same draws, in the same order
        assert torch.equal(x, sample["x"]) and torch.equal(acted, sample["guide_acted"])
    assert int(acted.sum()) == (8 if guide_rows == 40 else round(32 * guide_rows / (60 + guide_rows)))
