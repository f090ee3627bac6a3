"""Checkpoints grow with the data, not the replay capacity; in-process resume is exact (and warns where it
cannot be); rewritten files are replaced atomically."""

import csv
import json
import warnings
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict

from torchrl_safe.envs import SpyEnv, make_env
from torchrl_safe.envs.state import env_state
from torchrl_safe.modules import collection_policy
from torchrl_safe.training import (
    Checkpointer,
    OffPolicyTrainer,
    RunLogger,
    Schedule,
    build_actor,
    build_env,
    build_loss,
    build_optimizer,
    build_replay,
    build_target_updater,
    checkpoint_frames,
    evaluate_policy,
)
from torchrl_safe.training.run_log import _truncate_csv

ROOT = Path(__file__).resolve().parents[1]


def _rows(n, start=0):
    x = torch.arange(start, start + n, dtype=torch.float32)
    return TensorDict({"obs": x[:, None].expand(n, 64).clone(), "next": {"obs": x[:, None].expand(n, 64) + 1}},
                      [n])


def test_checkpoint_holds_the_filled_rows_not_the_capacity(tmp_path):
    replay = build_replay(100_000, 8)  # 100 000 rows x 128 floats: 51 MB once allocated
    replay.extend(_rows(50))
    Checkpointer(tmp_path).save({"frames": 50, "replay": replay.state_dict()})
    assert (tmp_path / "checkpoint.pt").stat().st_size < 100_000
    assert checkpoint_frames(tmp_path) == 50

    restored = build_replay(100_000, 8)
    restored.load_state_dict(Checkpointer(tmp_path).load()["replay"])
    assert len(restored) == 50 and restored._storage._storage.shape == (100_000,)
    torch.manual_seed(3)
    a = replay.sample()
    torch.manual_seed(3)
    b = restored.sample()
    assert torch.equal(a["obs"], b["obs"])
    for buf in (replay, restored):  # writing continues where it stopped
        buf.extend(_rows(10, start=50))
    assert torch.equal(replay._storage._storage[:60]["obs"], restored._storage._storage[:60]["obs"])


def test_a_wrapped_ring_buffer_keeps_its_order(tmp_path):
    replay = build_replay(40, 4)
    replay.extend(_rows(30))
    replay.extend(_rows(25, start=30))  # wraps: rows 40..54 overwrite 0..14
    Checkpointer(tmp_path).save({"frames": 55, "replay": replay.state_dict()})
    restored = build_replay(40, 4)
    restored.load_state_dict(Checkpointer(tmp_path).load()["replay"])
    assert torch.equal(restored._storage._storage["obs"], replay._storage._storage["obs"])
    replay.extend(_rows(3, start=55))
    restored.extend(_rows(3, start=55))
    assert torch.equal(restored._storage._storage["obs"], replay._storage._storage["obs"])


def _trainer(run_dir, total, env_factory=None, resume_frames=None):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("wcsac", overrides=["network.hidden_sizes=[8]"])
    torch.manual_seed(0)
    make = env_factory or (lambda seed: build_env(cfg.env, seed=seed))
    env = make(0)
    actor, _ = build_actor(env, cfg.network)
    loss, _ = build_loss(cfg, env, actor)
    eval_env = make_env("spy_unimodal", batch_size=2, seed=5)
    schedule = Schedule(total_frames=total, frames_per_batch=20, updates_per_batch=2, batch_size=8,
                        init_random_frames=20, update_after=20, log_every=20, eval_every=0, checkpoint_every=40)
    return OffPolicyTrainer(
        make_env=make, policy=collection_policy(actor), loss=loss, optimizer=build_optimizer(loss, 1e-3),
        target_updater=build_target_updater(loss, 0.005), replay=build_replay(1000, 8), schedule=schedule,
        run_dir=str(run_dir), seed=0, logger=RunLogger(run_dir, backend="none", resume_frames=resume_frames),
        progress=False,
    ), actor, eval_env


def _final(trainer, actor, eval_env):
    return evaluate_policy(eval_env, actor, 4, 25.0)["expected_return"], (Path(trainer.run_dir) / "progress.csv").read_text()


def test_extending_a_finished_run_equals_the_longer_run(tmp_path):
    long = _trainer(tmp_path / "long", 120)
    long[0].train()
    short = _trainer(tmp_path / "short", 80)
    short[0].train()
    extended = _trainer(tmp_path / "short", 120, resume_frames=80)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        extended[0].train(resume=True)
    assert not [w for w in caught if "differ" in str(w.message) or "cannot save" in str(w.message)]
    assert _final(*extended) == _final(*long)


def test_the_collector_adds_no_transform_and_does_not_warn(tmp_path):
    """The trainer's collectors (fresh and resumed) collect the env as built: no InitTracker appended, and none of
    torchrl 0.15's FutureWarnings that 0.16 would append one to any module policy's env."""
    for total, resume in ((40, False), (80, True)):
        trainer = _trainer(tmp_path, total, resume_frames=40 if resume else None)[0]
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            trainer.train(resume=resume)
        assert not [w for w in caught if "transforms required by the policy" in str(w.message)]
        assert "is_init" not in trainer.replay.sample().keys()


class _OpaqueSpy(SpyEnv):
    """An env that cannot save its state (as a third-party, gymnasium-wrapped env)."""

    get_state = None


def test_an_env_without_state_falls_back_with_a_warning(tmp_path):
    def make(seed):
        return _OpaqueSpy(batch_size=(1,), seed=seed)

    assert env_state(make(0)) is None
    _trainer(tmp_path, 40, env_factory=make)[0].train()
    trainer = _trainer(tmp_path, 80, env_factory=make, resume_frames=40)[0]
    with pytest.warns(UserWarning, match="will differ"):
        trainer.train(resume=True)
    assert trainer.frames == 80 and trainer.resumes == 1


# -- atomic rewrites ----------------------------------------------------------------------------
class _CrashingWriter:
    """A csv writer that dies after the header, like a process killed mid-rewrite."""

    def __init__(self, real):
        self.real = real

    def writerow(self, row):
        return self.real.writerow(row)

    def writerows(self, rows):
        raise KeyboardInterrupt("killed mid-write")


def test_a_kill_during_log_truncation_leaves_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "progress.csv"
    path.write_text("frames,x\r\n50,1.0\r\n100,2.0\r\n150,3.0\r\n")
    before = path.read_bytes()
    real = csv.writer
    monkeypatch.setattr(csv, "writer", lambda f, *a, **k: _CrashingWriter(real(f, *a, **k)))
    with pytest.raises(KeyboardInterrupt):
        _truncate_csv(path, 100, "frames")
    assert path.read_bytes() == before
    monkeypatch.undo()
    _truncate_csv(path, 100, "frames")
    assert path.read_bytes() == b"frames,x\r\n50,1.0\r\n100,2.0\r\n"
    assert [p.name for p in tmp_path.iterdir()] == ["progress.csv"]  # no temporary file left


def test_eval_json_is_replaced_by_rename(tmp_path, monkeypatch):
    (tmp_path / "eval.json").write_text('{"old": true}')
    env = make_env("spy_unimodal", batch_size=2, seed=0)
    actor, _ = build_actor(env, {"hidden_sizes": [4]})
    import os

    def no_rename(*args):
        raise KeyboardInterrupt("killed before the rename")

    monkeypatch.setattr(os, "replace", no_rename)
    with pytest.raises(KeyboardInterrupt):
        evaluate_policy(env, actor, 2, 25.0, run_dir=tmp_path)
    assert json.loads((tmp_path / "eval.json").read_text()) == {"old": True}
    monkeypatch.undo()
    evaluate_policy(env, actor, 2, 25.0, run_dir=tmp_path)
    assert "expected_cost" in json.loads((tmp_path / "eval.json").read_text())


def test_resuming_with_another_env_size_is_refused_cleanly(tmp_path):
    from torchrl_safe.io import FileFormatError

    _trainer(tmp_path, 40, env_factory=lambda seed: SpyEnv(batch_size=(1,), seed=seed))[0].train()
    trainer = _trainer(tmp_path, 80, env_factory=lambda seed: SpyEnv(batch_size=(2,), seed=seed), resume_frames=40)[0]
    with pytest.raises(FileFormatError, match="does not fit the env built from the current settings"):
        trainer.train(resume=True)
