"""torchrl_safe.training.guide_check: the guide's check in the student env, the epochs it keeps, the certification."""

import json

import pytest
import torch

from torchrl_safe.training import build_actor
from torchrl_safe.training.guide_check import GuideRefused, GuideSelection, check_guide, guide_check_env


def selection(tmp_path, **kw):
    return GuideSelection(tmp_path / "selection.json", student_env="sagui_static", limit=5.0, episodes=10, **kw)


def test_an_epoch_is_kept_when_within_the_limit_and_no_less_safe_than_the_last_kept(tmp_path):
    sel = selection(tmp_path)
    checks = [(100, 9.0), (200, 4.0), (300, 4.5), (400, 4.0), (500, 0.0), (600, 6.0), (700, 0.0)]
    kept = [sel.add(frames, cost, -1.0)["kept"] for frames, cost in checks]
    # over the limit (9, 6); less safe than the last kept (4.5 after 4); ties go to the later guide (4 after 4, 0 after 0)
    assert kept == [False, True, False, True, True, False, True]
    assert [r["frames"] for r in sel.kept] == [200, 400, 500, 700]
    assert not (tmp_path / "selection.json").exists()  # add() records, save() writes (once the kept file exists)
    sel.save()
    data = json.loads((tmp_path / "selection.json").read_text())
    assert (data["student_env"], data["limit"], data["episodes"]) == ("sagui_static", 5.0, 10)
    assert data["rows"][1] == {"frames": 200, "cost": 4.0, "return": -1.0, "kept": True}


def test_a_resumed_selection_keeps_the_rows_up_to_the_checkpoint(tmp_path):
    sel = selection(tmp_path)
    for frames, cost in [(100, 3.0), (200, 2.0), (300, 1.0)]:
        sel.add(frames, cost, 0.0)
    sel.save()
    resumed = selection(tmp_path, resume_frames=200)
    assert [r["frames"] for r in resumed.rows] == [100, 200]
    assert resumed.add(300, 2.5, 0.0)["kept"] is False  # judged against the rows it resumed with (last kept: 2.0)
    assert selection(tmp_path).rows == []  # a fresh start reads nothing back


def test_trusted_certifies_the_newest_kept_epoch_first_then_older_ones(tmp_path):
    sel = selection(tmp_path)
    for frames, cost in [(100, 4.0), (200, 1.0), (300, 0.0)]:
        sel.add(frames, cost, 0.0)
    certified = {300: 7.5, 200: 2.0, 100: 0.0}
    asked = []

    def certify(frames):
        asked.append(frames)
        return certified[frames], 0.3

    row = sel.trusted(20, certify)
    assert row["frames"] == 200 and asked == [300, 200]  # the newest failed (7.5 > 5), the next passed
    saved = {r["frames"]: r for r in json.loads((tmp_path / "selection.json").read_text())["rows"]}
    assert (saved[300]["certified_cost"], saved[200]["certified_cost"]) == (7.5, 2.0)
    assert saved[200]["certified_episodes"] == 20 and "certified_cost" not in saved[100]
    assert sel.trusted(0, lambda frames: pytest.fail("no certification with 0 episodes"))["frames"] == 300


def test_a_guide_is_refused_with_its_measured_costs(tmp_path):
    sel = selection(tmp_path)
    with pytest.raises(GuideRefused, match=r"limit 5 in the student env sagui_static \(10 episodes.*none was checked"):
        sel.trusted(20, lambda frames: (0.0, 0.0))
    sel.add(100, 9.0, 0.0)
    sel.add(200, 6.25, 0.0)
    with pytest.raises(GuideRefused, match=r"the safest, at frames=200, paid a mean episode cost of 6.25 > 5\. "
                                           r"Train longer\.$"):
        sel.trusted(20, lambda frames: (0.0, 0.0), hint="Train longer.")
    sel.add(300, 1.0, 0.0)
    sel.add(400, 0.5, 0.0)
    with pytest.raises(GuideRefused, match=r"no kept guide epoch passed its certification in the student env "
                                           r"sagui_static \(20 episodes.*limit 5\): frames=400: 8\.00; frames=300: 5\.50"):
        sel.trusted(20, lambda frames: (8.0 if frames == 400 else 5.5, 0.0))


def test_check_guide_repeats_exactly_and_leaves_the_callers_stream_alone():
    env = guide_check_env({"name": "spy_unimodal", "eval_num_envs": 2}, 7, ["observation"])
    torch.manual_seed(0)
    guide, _ = build_actor(env, {"hidden_sizes": [8]})
    torch.manual_seed(123)
    untouched = torch.rand(3)
    torch.manual_seed(123)
    first = check_guide(env, guide, 4, seed=11)
    assert torch.equal(torch.rand(3), untouched)  # the caller's random stream is where it was before the check
    torch.manual_seed(5)
    assert check_guide(env, guide, 4, seed=11) == first  # the same starts and actions whatever the caller's stream
    assert check_guide(env, guide, 4, seed=12) != first
