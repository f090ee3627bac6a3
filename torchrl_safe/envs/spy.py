r"""The Spy game of section 4.3.1 (eq 4.5-4.6): Spy-Unimodal and Spy-Bimodal.

A spy goes on ``n_missions`` missions. On each, the action :math:`a \in [0, 1]` picks a
risk: the reward and cost are drawn as

.. math::
    r(a) \sim U(-0.25 + a,\; 0.75 + a + 0.5 a^2) \quad (4.5) \qquad
    c(a) \sim U(0.5 a,\; 1.5 a) \quad (4.6)

so :math:`E[r|a] = 0.25 + a + 0.25 a^2` and :math:`E[c|a] = a`.

* **Unimodal**: the episode ends after the last mission; the cost-return is a sum of many
  independent draws, close to Gaussian. Cost limit ``d = 25``.
* **Bimodal**: after 5 missions the spy retires early unless the average reward per
  mission exceeds 0.15. A large fraction of episodes end there, so the cost-return is
  bimodal. Cost limit ``d = 15``.

Settings that reproduce the published code rather than the text (see the errata):
``n_missions=99`` and ``retirement_check="every"`` (test ``return <= 0.15 * t`` at every
mission ``t > 5`` rather than once at ``t = 5``).

The observation is the mission counter ``t / n_missions`` (``[*B, 1]``), or a one-hot of
``t`` (``[*B, n_missions]``) with ``one_hot=True``. Every random draw comes from a
``torch.Generator`` seeded by :meth:`set_seed`.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_safe.conventions import COST_KEY
from torchrl_safe.envs.registry import register_env
from torchrl_safe.envs.specs import done_spec
from torchrl_safe.envs.state import TensorEnvState

RETIREMENT_CHECKS = ("once", "every")


class SpyEnv(TensorEnvState, EnvBase):
    """Batched Spy game (``batch_size=[B]``).

    Args:
        bimodal: enable early retirement (Spy-Bimodal).
        n_missions: number of missions of a full episode (text: 100, published code: 99).
        retirement_check: ``"once"`` (text: one test after mission 5) or ``"every"``
            (published code: a test at every mission after the 5th).
        retirement_after: the mission after which retirement is tested (5).
        retirement_threshold: the average reward per mission needed to stay (0.15).
        one_hot: one-hot observation of the mission counter instead of the scaled counter.
        cost_limit: the episode cost limit ``d`` exposed to recipes (25 / 15 by default).
    """

    _state_tensors = ("_mission", "_return")

    _has_frame_skip = True  # no frame skip: keep torchrl from wrapping the env

    def __init__(
        self,
        bimodal: bool = False,
        n_missions: int = 100,
        retirement_check: str = "once",
        retirement_after: int = 5,
        retirement_threshold: float = 0.15,
        one_hot: bool = False,
        cost_limit: float | None = None,
        batch_size=(1,),
        seed: int | None = None,
        device="cpu",
    ):
        if n_missions < 1:
            raise ValueError(f"n_missions={n_missions} is not allowed: it must be >= 1.")
        if retirement_check not in RETIREMENT_CHECKS:
            raise ValueError(
                f"retirement_check={retirement_check!r} is not allowed; allowed: {RETIREMENT_CHECKS}."
            )
        super().__init__(batch_size=torch.Size(batch_size), device=device)
        self.bimodal = bimodal
        self.n_missions = int(n_missions)
        self.retirement_check = retirement_check
        self.retirement_after = int(retirement_after)
        self.retirement_threshold = float(retirement_threshold)
        self.one_hot = one_hot
        self.cost_limit = float(cost_limit if cost_limit is not None else (15.0 if bimodal else 25.0))
        self.max_episode_steps = self.n_missions
        self._rng = torch.Generator(device=self.device)
        self._mission = torch.zeros(self.batch_size, dtype=torch.long, device=self.device)
        self._return = torch.zeros(self.batch_size, device=self.device)
        self._make_specs()
        self.set_seed(0 if seed is None else seed)

    def _make_specs(self):
        B = self.batch_size
        obs_dim = self.n_missions if self.one_hot else 1
        self.observation_spec = Composite(
            observation=Bounded(0.0, 1.0, shape=(*B, obs_dim), device=self.device),
            mission=Categorical(self.n_missions + 1, shape=(*B, 1), dtype=torch.long, device=self.device),
            **{COST_KEY: Bounded(0.0, 1.5, shape=(*B, 1), device=self.device)},
            shape=B,
            device=self.device,
        )
        self.action_spec = Bounded(0.0, 1.0, shape=(*B, 1), device=self.device)
        self.reward_spec = Unbounded(shape=(*B, 1), device=self.device)
        self.full_done_spec = done_spec(B, self.device)

    # -- helpers -------------------------------------------------------------------
    def _observe(self) -> torch.Tensor:
        t = self._mission
        if self.one_hot:
            return torch.nn.functional.one_hot(t.clamp_max(self.n_missions - 1), self.n_missions).float()
        return (t.float() / self.n_missions).unsqueeze(-1)

    def _uniform(self, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
        u = self._rand(low.shape)
        return low + (high - low) * u

    # -- EnvBase API ---------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is None:
            self._mission.zero_()
            self._return.zero_()
        else:
            reset = reset.reshape(self.batch_size)
            self._mission[reset] = 0
            self._return[reset] = 0.0
        zeros = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device)
        return TensorDict(
            {
                "observation": self._observe(),
                "mission": self._mission.unsqueeze(-1).clone(),
                COST_KEY: torch.zeros((*self.batch_size, 1), device=self.device),
                "done": zeros,
                "terminated": zeros.clone(),
                "truncated": zeros.clone(),
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        a = tensordict.get("action").reshape(self.batch_size).clamp(0.0, 1.0)
        reward = self._uniform(-0.25 + a, 0.75 + a + 0.5 * a**2)
        cost = self._uniform(0.5 * a, 1.5 * a)
        self._mission += 1
        self._return += reward
        t = self._mission
        done = t >= self.n_missions
        if self.bimodal:
            poor = self._return <= self.retirement_threshold * t
            if self.retirement_check == "once":
                check = t == self.retirement_after
            else:
                check = t > self.retirement_after
            done = done | (check & poor)
        done = done.unsqueeze(-1)
        return TensorDict(
            {
                "observation": self._observe(),
                "mission": t.unsqueeze(-1).clone(),
                "reward": reward.unsqueeze(-1),
                COST_KEY: cost.unsqueeze(-1),
                "done": done,
                "terminated": done.clone(),
                "truncated": torch.zeros_like(done),
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def _set_seed(self, seed: int | None):
        self._rng.manual_seed(int(seed) if seed is not None else torch.seed())


def _spy_factory(bimodal: bool):
    def factory(batch_size, seed, device, **overrides):
        return SpyEnv(bimodal=bimodal, batch_size=batch_size, seed=seed, device=device, **overrides)

    return factory


register_env("spy_unimodal", "Spy game, unimodal cost-return (eq 4.5-4.6), d=25")(_spy_factory(False))
register_env("spy_bimodal", "Spy game with early retirement, bimodal cost-return, d=15")(_spy_factory(True))
