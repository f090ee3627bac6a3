"""A replay buffer wrapper that records the behaviour policy's training episodes (SaGui, figure 5.7).

Chapter 5's claim is about pi_b *while it trains*: its episode costs as collected, and how much of the collection
the guide did. Those are in the collected batches, not in the replay buffer (whose rows may be relabelled, and
whose old rows are overwritten), so :class:`EpisodeTap` reads them on the way in: every ``extend`` counts the
steps, the steps the guide acted in (``GUIDE_ACTED_KEY`` of :class:`GuideStudentPolicy`) and the episodes that
ended, with their summed reward and cost (``RewardSum`` / ``EpisodeCost``). A ``relabel`` callable (for instance
:class:`~torchrl_safe.transforms.InterventionCost`) then changes the stored copy only, so the recorded costs are
the env's. Everything else (``sample``, ``ready``, ``batch_size``, ...) is the wrapped buffer's.
"""

from __future__ import annotations

import math

from torchrl_safe.collectors.switch_policy import GUIDE_ACTED_KEY
from torchrl_safe.conventions import EPISODE_COST_KEY


class EpisodeTap:
    """``replay`` wrapped so that each ``extend`` also records the ended training episodes and the guide's steps.

    Args:
        replay: the buffer the batches go to (a tensordict replay buffer, :class:`MixtureReplay`, ...).
        relabel: optional callable applied to a batch after it is recorded and before it is stored.
        reward_key: the episode-return entry under ``"next"`` (``RewardSum``'s default).
    """

    def __init__(self, replay, relabel=None, reward_key: str = "episode_reward"):
        self.replay = replay
        self.relabel = relabel
        self.reward_key = reward_key
        self.frames = 0
        self.guide_frames = 0
        self.episodes: list[tuple[int, float, float]] = []  # (frames at the episode's end, return, cost)

    def extend(self, data):
        nxt = data.get("next")
        done = nxt.get("done").reshape(-1)
        self.frames += done.numel()
        acted = data.get(GUIDE_ACTED_KEY, None)
        if acted is not None:
            self.guide_frames += int(acted.reshape(done.numel(), -1).any(-1).sum())
        if bool(done.any()):
            ret = nxt.get(self.reward_key).reshape(done.numel(), -1).sum(-1)[done]
            cost = nxt.get(EPISODE_COST_KEY).reshape(done.numel(), -1).sum(-1)[done]
            self.episodes += [(self.frames, float(r), float(c)) for r, c in zip(ret, cost)]
        return self.replay.extend(data if self.relabel is None else self.relabel(data))

    def since(self, frames: int) -> tuple[float, float, int]:
        """Mean return, mean cost and number of the episodes that ended after ``frames`` (NaN, NaN, 0 if none)."""
        rows = [(r, c) for f, r, c in self.episodes if f > frames]
        if not rows:
            return math.nan, math.nan, 0
        return sum(r for r, _ in rows) / len(rows), sum(c for _, c in rows) / len(rows), len(rows)

    def __getattr__(self, name):  # sample, ready, batch_size, ... of the wrapped buffer
        if name == "replay":
            raise AttributeError(name)
        return getattr(self.replay, name)

    def __len__(self):
        return len(self.replay)

    def state_dict(self):
        return {"replay": self.replay.state_dict(), "frames": self.frames, "guide_frames": self.guide_frames,
                "episodes": self.episodes}

    def load_state_dict(self, state):
        self.replay.load_state_dict(state["replay"])
        self.frames, self.episodes = state["frames"], [tuple(e) for e in state["episodes"]]
        self.guide_frames = int(state.get("guide_frames", 0))
