"""Files a user can hand over are loaded weights-only and refused, with their path, when they are not what
they should be: crafted pickles never run, corrupt/truncated/foreign files give one clear message."""

import os
import sys
from pathlib import Path

import pytest
import torch

from tests import launch
from tests.conftest import TINY
from torchrl_safe.envs import make_env
from torchrl_safe.io import FileFormatError, read_json
from torchrl_safe.modules import load_policy, save_policy
from torchrl_safe.training import Checkpointer, build_actor, checkpoint_frames
from torchrl_safe.training.checkpoint import KILL_ENV

REPO = Path(__file__).resolve().parents[1]


class _Marker:
    """Unpickling this creates ``path``: what a malicious file would do with a shell command."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (Path.touch, (Path(self.path),))


def _crafted(path: Path, marker: Path, like_policy: bool) -> Path:
    payload = {"format": "torchrl_safe.policy/1", "kind": "tanh_normal", "exploit": _Marker(marker)} if like_policy \
        else {"frames": 100, "exploit": _Marker(marker)}
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(payload, path)
    assert not marker.exists()
    return path


def _recipe(script, *args):
    env = {k: v for k, v in os.environ.items() if k != KILL_ENV}
    return launch.run([sys.executable, str(REPO / "recipes" / script), *args], capture_output=True, text=True,
                      timeout=300, env=env)


def test_crafted_policy_is_refused_by_evaluate_and_sagui(tmp_path):
    marker = tmp_path / "pwned"
    run = tmp_path / "run"
    policy = _crafted(run / "policy.pt", marker, like_policy=True)
    (run / ".hydra").mkdir()
    (run / ".hydra" / "config.yaml").write_text("env: {name: spy_unimodal, cost_limit: 25.0}\nalpha: 1.0\n")
    out = _recipe("evaluate.py", f"run_dir={run}", "episodes=2")
    assert out.returncode != 0 and "Refused" in out.stderr and str(policy) in out.stderr, out.stderr[-2000:]
    assert "Traceback" not in out.stderr
    out = _recipe("sagui.py", "stage=student", f"guide={policy}", "env=spy_unimodal", f"hydra.run.dir={tmp_path / 's'}")
    assert out.returncode != 0 and "Refused" in out.stderr and str(policy) in out.stderr, out.stderr[-2000:]
    assert not marker.exists()


def test_crafted_checkpoint_is_refused_on_resume(tmp_path):
    marker = tmp_path / "pwned"
    ckpt = _crafted(tmp_path / "run" / "checkpoint.pt", marker, like_policy=False)
    out = _recipe("wcsac.py", *TINY, "resume=true", f"hydra.run.dir={tmp_path / 'run'}")
    assert out.returncode != 0 and "Refused" in out.stderr and str(ckpt) in out.stderr, out.stderr[-2000:]
    assert not marker.exists()
    cem_ckpt = _crafted(tmp_path / "cem_run" / "checkpoint.pt", marker, like_policy=False)  # its own run dir
    out = _recipe("cem.py", "env=basicnav", "epochs=2", "num_trajectories=2", "horizon=20", "algo.k=3",
                  "resume=true", f"hydra.run.dir={tmp_path / 'cem_run'}")
    assert out.returncode != 0 and "Refused" in out.stderr and str(cem_ckpt) in out.stderr, out.stderr[-2000:]
    assert not marker.exists()
    with pytest.raises(FileFormatError, match="checkpoint"):
        Checkpointer(tmp_path / "run").load()
    assert not marker.exists()


def _good_checkpoint(run_dir: Path) -> Path:
    Checkpointer(run_dir).save({"frames": 100, "weights": torch.randn(5000)})
    return run_dir / "checkpoint.pt"


@pytest.mark.parametrize("damage", ["random_bytes", "truncated", "empty", "wrong_payload", "old_format"])
def test_damaged_checkpoint_names_the_file(tmp_path, damage):
    path = _good_checkpoint(tmp_path)
    data = path.read_bytes()
    if damage == "random_bytes":
        path.write_bytes(os.urandom(2000))
    elif damage == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif damage == "empty":
        path.write_bytes(b"")
    elif damage == "wrong_payload":
        torch.save([1, 2, 3], path)
    else:
        torch.save({"frames": 100, "loss": {}}, path)
    for read in (lambda: checkpoint_frames(tmp_path), lambda: Checkpointer(tmp_path).load()):
        with pytest.raises(FileFormatError) as err:
            read()
        assert str(path) in str(err.value) and "checkpoint" in str(err.value)


def test_checkpoint_round_trip_restores_rng_as_plain_values(tmp_path):
    import random

    import numpy as np

    ckpt = Checkpointer(tmp_path)
    ckpt.save({"frames": 7})
    expected = (torch.rand(3), np.random.rand(3), random.random())
    torch.rand(10), np.random.rand(10), random.random()
    state = ckpt.load()
    assert checkpoint_frames(tmp_path) == 7 and state["header"]["frames"] == 7
    again = (torch.rand(3), np.random.rand(3), random.random())
    assert torch.equal(expected[0], again[0]) and np.array_equal(expected[1], again[1]) and expected[2] == again[2]
    torch.load(tmp_path / "checkpoint.pt", weights_only=True)  # nothing but tensors and plain values


@pytest.mark.parametrize("damage", ["random_bytes", "truncated", "wrong_payload", "wrong_weights"])
def test_damaged_policy_names_the_file(tmp_path, damage):
    env = make_env("spy_unimodal", batch_size=1)
    actor, net = build_actor(env, {"hidden_sizes": [4]})
    path = save_policy(tmp_path / "policy.pt", actor, "tanh_normal", net)
    data = path.read_bytes()
    if damage == "random_bytes":
        path.write_bytes(os.urandom(1000))
    elif damage == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif damage == "wrong_payload":
        torch.save({"frames": 1}, path)
    else:
        payload = torch.load(path, weights_only=True)
        payload["net"]["hidden_sizes"] = [5]
        torch.save(payload, path)
    with pytest.raises(FileFormatError) as err:
        load_policy(path)
    assert str(path) in str(err.value)


def test_json_that_is_not_json_names_the_file(tmp_path):
    path = tmp_path / "curves.json"
    path.write_text('{"rows": [1, 2')
    with pytest.raises(FileFormatError, match="curves.json is not the curves file: it is not valid JSON"):
        read_json(path, "the curves file")


def test_aggregate_names_a_damaged_eval_json(tmp_path):
    import importlib.util

    spec = importlib.util.spec_from_file_location("aggregate_recipe", REPO / "recipes" / "aggregate.py")
    aggregate = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(aggregate)
    bad = tmp_path / "run0" / "eval.json"
    bad.parent.mkdir()
    bad.write_text("{not json")
    with pytest.raises(FileFormatError, match="eval.json is not an eval.json .*not valid JSON"):
        aggregate.summarise(tmp_path)
    bad.write_text('{"expected_return": 1.0}')
    with pytest.raises(FileFormatError, match=r"eval.json is not an eval.json .* it lacks '"):
        aggregate.summarise(tmp_path)


def test_a_guides_cost_critic_is_loaded_weights_only(tmp_path):
    from torchrl_safe.modules import build_state_action_critic, load_critic

    marker = tmp_path / "pwned"
    with pytest.raises(FileFormatError, match=str(tmp_path / "crafted.pt")):
        load_critic(_crafted(tmp_path / "crafted.pt", marker, like_policy=True))
    assert not marker.exists()
    # a critic entry that is not one is refused with the file's path; a file without critics gives None
    actor, net = build_actor(make_env("spy_unimodal", batch_size=1, seed=0), {"hidden_sizes": [4]})
    critic = build_state_action_critic(net["observation_dim"], 1, [4], out_key="cost_value")
    good = save_policy(tmp_path / "g.pt", actor, "tanh_normal", net, critics={"cost": {
        "kind": "state_action", "net": {"observation_dim": net["observation_dim"], "action_dim": 1,
                                        "hidden_sizes": [4], "out_key": "cost_value"},
        "state_dict": critic.state_dict(), "info": {"d_bar": 0.5}}})
    loaded, info = load_critic(good)
    assert info == {"d_bar": 0.5} and not any(p.requires_grad for p in loaded.parameters())
    assert load_critic(save_policy(tmp_path / "plain.pt", actor, "tanh_normal", net)) is None
    payload = torch.load(good, weights_only=True)
    payload["critics"]["cost"]["state_dict"] = {"module.0.weight": torch.zeros(2, 2)}
    torch.save(payload, tmp_path / "bad.pt")
    with pytest.raises(FileFormatError, match="bad.pt: the weights of its critic 'cost' do not fit"):
        load_critic(tmp_path / "bad.pt")
