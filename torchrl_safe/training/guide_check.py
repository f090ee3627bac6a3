"""A guide the student can trust (chapter 5; issue 12): measured where the student trains, kept, certified.

SaGui's safe training rests on the guide being safe in the *student's* task. In the text that follows from
Assumptions 5.2-5.3 (d of the guide's task <= the student's; Ξ a Q^c-irrelevance abstraction), which make a guide
safe in its own task safe in the student's. The envs here do not meet 5.3: the guide env's episodes are shorter and
start elsewhere, and on ``sagui_static`` a guide that paid 4.8 per episode in the guide env paid 91 in the student
env. So a guide is measured acting alone in the student env through Ξ, from the student's starts, with its horizon
and cost (:func:`guide_check_env`, :func:`check_guide`).

:class:`GuideSelection` runs that check on every guide epoch, keeps the safest epoch within the limit, and before the
guide is trusted certifies it on more episodes from other starts (a few check episodes cannot certify a guide: one
kept at 0.00 over 10 check episodes paid 10.3 over 20 others); a guide that passes neither is refused with its
measured cost (:class:`GuideRefused`). The per-epoch check, the keep rule and the certification are not in the text,
whose guide is saved at the end of its training whatever its cost.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType

from torchrl_safe.collectors import MappedGuide
from torchrl_safe.evaluation import run_episodes
from torchrl_safe.io import atomic_write_text, read_json
from torchrl_safe.training.builders import build_env
from torchrl_safe.transforms import SafetyMapping

CHECK_SEED = 3_000_017  # offset of the per-epoch checks' env and action streams: the same starts for every guide
CERTIFY_SEED = 4_000_037  # offset of the certification's: other starts than the per-epoch checks'


class GuideRefused(Exception):
    """A guide that does not meet its cost limit in the student env (no ``policy.pt`` is trusted)."""


def guide_check_env(env_cfg, seed: int, guide_keys, num_envs: int | None = None) -> TransformedEnv:
    """The student env (``env_cfg``: its starts, horizon and cost) with the safety mapping onto ``guide_keys``."""
    env = build_env(env_cfg, seed, num_envs or env_cfg.get("eval_num_envs", 10))
    env.append_transform(SafetyMapping.for_env(env.base_env, guide_keys))
    return env


def check_guide(env, guide, episodes: int, seed: int) -> tuple[float, float]:
    """Mean episode (cost, return) of ``guide`` acting alone in ``env`` (from :func:`guide_check_env`) through Ξ.

    The env is re-seeded and the guide's actions drawn from a stream seeded with ``seed`` each time, so every guide
    checked with one ``seed`` meets the same starts; the caller's random stream is left untouched. The guide samples
    its actions, as it does inside the behaviour policy.
    """
    env.set_seed(seed)
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        eps = run_episodes(env, MappedGuide(guide), episodes, exploration=ExplorationType.RANDOM)
    return float(eps.costs.mean()), float(eps.returns.mean())


class GuideSelection:
    """Every guide epoch's check in the student env and the epochs it keeps, written to ``path`` (``selection.json``).

    An epoch is kept when its mean check cost is within ``limit`` and no higher than the last kept epoch's (ties go
    to the later, longer-trained guide), so the kept epochs grow safer; each stays a candidate for
    :meth:`trusted`. On resume (``resume_frames``) the rows up to the checkpoint are read back and later ones dropped.

    Args:
        path: the JSON file.
        student_env: the student env's name (recorded, and named in refusals).
        limit: the guide's episode cost limit in the student env.
        episodes: episodes per check (recorded, and named in refusals).
        resume_frames: the checkpoint's frames when resuming, else None (a fresh selection).
    """

    def __init__(self, path, *, student_env: str, limit: float, episodes: int, resume_frames: int | None = None):
        self.path = Path(path)
        self.data = {"student_env": student_env, "limit": float(limit), "episodes": int(episodes), "rows": []}
        if resume_frames is not None and self.path.exists():
            old = read_json(self.path, "the selection.json a SaGui guide run writes")
            self.data["rows"] = [r for r in old["rows"] if r["frames"] <= resume_frames]

    @property
    def limit(self) -> float:
        return self.data["limit"]

    @property
    def rows(self) -> list[dict]:
        return self.data["rows"]

    @property
    def kept(self) -> list[dict]:
        return [r for r in self.rows if r["kept"]]

    def add(self, frames: int, cost: float, ret: float) -> dict:
        """Record one epoch's check; its row says whether it is kept. Call :meth:`save` once the kept file exists."""
        kept = self.kept
        keep = cost <= self.limit and (not kept or cost <= kept[-1]["cost"])
        row = {"frames": int(frames), "cost": float(cost), "return": float(ret), "kept": bool(keep)}
        self.rows.append(row)
        return row

    def save(self) -> None:
        atomic_write_text(self.path, json.dumps(self.data, indent=1))

    def trusted(self, episodes: int, certify: Callable[[int], tuple[float, float]], hint: str = "") -> dict:
        """The kept epoch to trust: the newest whose mean cost over ``episodes`` more episodes (``certify(frames)``
        -> (cost, return), on other starts than the checks') is within the limit, older kept epochs in turn.

        ``episodes=0`` trusts the newest kept epoch on its check alone. Raises :class:`GuideRefused` when no epoch
        was kept or none passes, with the measured costs and ``hint`` (what the user can do).
        """
        kept, limit, env = self.kept, self.limit, self.data["student_env"]
        if not kept:
            best = min(self.rows, key=lambda r: r["cost"]) if self.rows else None
            measured = (f"the safest, at frames={best['frames']}, paid a mean episode cost of {best['cost']:.2f}"
                        if best else "none was checked")
            raise GuideRefused(f"no guide epoch met the guide's cost limit {limit:g} in the student env {env} "
                               f"({self.data['episodes']} episodes through the safety mapping): {measured} > "
                               f"{limit:g}. {hint}".rstrip())
        if not episodes:
            return kept[-1]
        tried = []
        for row in reversed(kept):  # the newest (and, by the keep rule, the safest) first
            cost, ret = certify(row["frames"])
            row.update(certified_cost=cost, certified_return=ret, certified_episodes=int(episodes))
            self.save()
            print(f"guide certification in {env}: frames={row['frames']} cost={cost:.2f} over {episodes} episodes "
                  f"(limit {limit:g}){' passed' if cost <= limit else ''}", flush=True)
            if cost <= limit:
                return row
            tried.append(f"frames={row['frames']}: {cost:.2f}")
        raise GuideRefused(f"no kept guide epoch passed its certification in the student env {env} ({episodes} "
                           f"episodes through the safety mapping, limit {limit:g}): {'; '.join(tried)}. "
                           f"{hint}".rstrip())
