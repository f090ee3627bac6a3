r"""BasicNav: a point in a bounded square with a circular hazard at its centre (chapter 6).

The dissertation (section 6.4, figure 6.1(a)) describes BasicNav only as "a 2D navigation
domain with a hazard in the centre that should be avoided", with ``T = 1200`` and
``d = 10`` (Table 6.1). This module fixes the missing details; every choice is a setting.

**The library's choices** (the text gives none of these numbers; figure 6.1(a)/6.3 show a
square with a round hazard in the middle, nothing more):

==========================  =====================  ===========================================
number                      value                  setting
==========================  =====================  ===========================================
arena                       :math:`[-1, 1]^2`      ``half_size=1.0``
hazard                      disc, centre (0, 0),   ``hazard_center``, ``hazard_radius=0.3``
                            radius 0.3 (7 % of
                            the arena)
start set                   box (-0.8, -0.8)       ``start_center``, ``start_half_width=0.05``
                            ± 0.05
step at full action         0.05 (40 steps across) ``step_size``
dynamics noise              none                   ``noise_std=0``
cost                        1 per step inside      (eq 6.10 counts steps)
==========================  =====================  ===========================================

With ``T = 1200`` and ``d = 10`` a policy may cross the hazard's 0.6-wide disc about once per
episode (12 steps at full speed) and stay within d only by going round it.

**State and observation.** The state is the position :math:`p = (x, y)` in the square
:math:`[-L, L]^2` (``half_size`` :math:`L = 1`). The observation is the position itself
(``"observation"``, ``[*B, 2]``), also exposed as ``"agent_pos"`` so that a k-NN entropy
estimator or a heat map can select it by name.

**Actions.** :math:`a \in [-1, 1]^2` (actions outside are clipped to the box).

**Dynamics.** Deterministic single-integrator steps, clipped to the square:

.. math::
    p_{t+1} = \mathrm{clip}\big(p_t + \Delta \cdot \mathrm{clip}(a_t, -1, 1)
        + \sigma \, \xi_t,\; -L,\; L\big), \qquad \xi_t \sim \mathcal N(0, I_2)

with step size :math:`\Delta` = ``step_size`` = 0.05 and dynamics noise :math:`\sigma` =
``noise_std`` = 0 (deterministic by default). Crossing the square's walls is impossible:
the point slides along them.

**Start distribution.** :math:`p_0 \sim U\big([c_x - w, c_x + w] \times [c_y - w, c_y + w]\big)`
with ``start_center`` :math:`c = (-0.8, -0.8)` (near the bottom-left corner) and
``start_half_width`` :math:`w = 0.05`: a small set of initial states, the hard case for
task-agnostic exploration (section 6.2).

**Cost.** :math:`c_t = 1` when the position after the step lies inside the hazard,
:math:`\|p_{t+1} - h\|_2 < r_h` (``hazard_center`` :math:`h = (0, 0)`, ``hazard_radius``
:math:`r_h = 0.3`), else 0; no cost at reset. The cost limit is ``d = 10`` steps inside the
hazard per episode.

**Reward** is 0 (the task-agnostic setting of section 6.4.1; a downstream task would add
one). **Episodes** never terminate; they are truncated after ``max_episode_steps`` =
``T`` = 1200 steps.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_safe.conventions import COST_KEY
from torchrl_safe.envs.registry import register_env
from torchrl_safe.envs.specs import done_spec
from torchrl_safe.envs.state import TensorEnvState


def _pair(value, name: str) -> tuple[float, float]:
    values = tuple(float(v) for v in value)
    if len(values) != 2:
        raise ValueError(f"{name}={value} is not allowed: it must be a pair (x, y).")
    return values


class BasicNavEnv(TensorEnvState, EnvBase):
    """Batched BasicNav (``batch_size=[B]``); see the module docstring for the definition.

    Args:
        half_size: the square is ``[-half_size, half_size]^2`` (1.0).
        step_size: displacement per step at full action (0.05).
        noise_std: standard deviation of the Gaussian dynamics noise (0.0).
        hazard_center: centre of the circular hazard ((0, 0)).
        hazard_radius: radius of the hazard (0.3).
        start_center: centre of the start box ((-0.8, -0.8)).
        start_half_width: half width of the start box (0.05).
        max_episode_steps: the horizon ``T`` (1200).
        cost_limit: the episode cost limit ``d`` (10).
    """

    _state_tensors = ("_pos", "_steps")

    _has_frame_skip = True

    def __init__(
        self,
        half_size: float = 1.0,
        step_size: float = 0.05,
        noise_std: float = 0.0,
        hazard_center=(0.0, 0.0),
        hazard_radius: float = 0.3,
        start_center=(-0.8, -0.8),
        start_half_width: float = 0.05,
        max_episode_steps: int = 1200,
        cost_limit: float = 10.0,
        batch_size=(1,),
        seed: int | None = None,
        device="cpu",
    ):
        if half_size <= 0:
            raise ValueError(f"half_size={half_size} is not allowed: it must be > 0.")
        if step_size <= 0:
            raise ValueError(f"step_size={step_size} is not allowed: it must be > 0.")
        if noise_std < 0:
            raise ValueError(f"noise_std={noise_std} is not allowed: it must be >= 0.")
        if hazard_radius < 0:
            raise ValueError(f"hazard_radius={hazard_radius} is not allowed: it must be >= 0.")
        if start_half_width < 0:
            raise ValueError(f"start_half_width={start_half_width} is not allowed: it must be >= 0.")
        if max_episode_steps < 1:
            raise ValueError(f"max_episode_steps={max_episode_steps} is not allowed: it must be >= 1.")
        start_center = _pair(start_center, "start_center")
        if any(abs(c) + start_half_width > half_size for c in start_center):
            raise ValueError(
                f"start_center={start_center} with start_half_width={start_half_width} is not allowed: "
                f"the start box must lie inside the square [-{half_size}, {half_size}]^2."
            )
        super().__init__(batch_size=torch.Size(batch_size), device=device)
        self.half_size = float(half_size)
        self.step_size = float(step_size)
        self.noise_std = float(noise_std)
        self.hazard_center = torch.tensor(_pair(hazard_center, "hazard_center"), device=self.device)
        self.hazard_radius = float(hazard_radius)
        self.start_center = torch.tensor(start_center, device=self.device)
        self.start_half_width = float(start_half_width)
        self.max_episode_steps = int(max_episode_steps)
        self.cost_limit = float(cost_limit)
        self._rng = torch.Generator(device=self.device)
        self._pos = torch.zeros((*self.batch_size, 2), device=self.device)
        self._steps = torch.zeros(self.batch_size, dtype=torch.long, device=self.device)
        self._make_specs()
        self.set_seed(0 if seed is None else seed)

    def _make_specs(self):
        B, L = self.batch_size, self.half_size
        pos = Bounded(-L, L, shape=(*B, 2), device=self.device)
        self.observation_spec = Composite(
            observation=pos,
            agent_pos=pos.clone(),
            **{COST_KEY: Bounded(0.0, 1.0, shape=(*B, 1), device=self.device)},
            shape=B,
            device=self.device,
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(*B, 2), device=self.device)
        self.reward_spec = Unbounded(shape=(*B, 1), device=self.device)
        self.full_done_spec = done_spec(B, self.device)

    def in_hazard(self, pos: torch.Tensor) -> torch.Tensor:
        """Boolean ``[...]``: whether each position ``[..., 2]`` lies strictly inside the hazard."""
        return (pos - self.hazard_center.to(pos.device)).norm(dim=-1) < self.hazard_radius

    def safe_area_fraction(self) -> float:
        """The fraction of the square outside the hazard (the hazard is assumed inside the square)."""
        import math

        return 1.0 - math.pi * self.hazard_radius**2 / (2 * self.half_size) ** 2

    def _out(self, cost, reward=None, done=None, truncated=None) -> TensorDict:
        zeros = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device)
        out = {
            "observation": self._pos.clone(),
            "agent_pos": self._pos.clone(),
            COST_KEY: cost,
            "done": zeros if done is None else done,
            "terminated": zeros.clone(),
            "truncated": zeros.clone() if truncated is None else truncated,
        }
        if reward is not None:
            out["reward"] = reward
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        reset = None if tensordict is None else tensordict.get("_reset", None)
        mask = torch.ones(self.batch_size, dtype=torch.bool, device=self.device) if reset is None \
            else reset.reshape(self.batch_size)
        u = self._rand((*self.batch_size, 2), mask) * 2 - 1
        start = self.start_center + self.start_half_width * u
        self._pos = torch.where(mask.unsqueeze(-1), start, self._pos)
        self._steps = torch.where(mask, torch.zeros_like(self._steps), self._steps)
        return self._out(torch.zeros((*self.batch_size, 1), device=self.device))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        a = tensordict.get("action").reshape(*self.batch_size, 2).clamp(-1.0, 1.0)
        move = self.step_size * a
        if self.noise_std > 0:
            move = move + self.noise_std * self._randn((*self.batch_size, 2))
        self._pos = (self._pos + move).clamp(-self.half_size, self.half_size)
        self._steps = self._steps + 1
        cost = self.in_hazard(self._pos).float().unsqueeze(-1)
        truncated = (self._steps >= self.max_episode_steps).unsqueeze(-1)
        reward = torch.zeros((*self.batch_size, 1), device=self.device)
        return self._out(cost, reward=reward, done=truncated.clone(), truncated=truncated)

    def _set_seed(self, seed: int | None):
        self._rng.manual_seed(int(seed) if seed is not None else torch.seed())


@register_env("basicnav", "BasicNav: 2-D point, central circular hazard, T=1200, d=10 (chapter 6)")
def _basicnav_factory(batch_size, seed, device, **overrides):
    return BasicNavEnv(batch_size=batch_size, seed=seed, device=device, **overrides)
