r"""Constrained MountainCar and CartPole (chapter 6), batched torch re-implementations.

Both follow gymnasium's classic-control equations step for step (``MountainCarContinuous-v0``
and ``CartPole-v1`` with Euler integration), with continuous actions and a cost region
added. The dissertation does not define the cost regions exactly (section 6.4: "not go
too far to the left" for MountainCar, "keep the cart in a certain region" for CartPole);
the defaults below are those of a third-party port, and both are settings.

**MountainCar** (``mountaincar``; state :math:`(x, v)`, action :math:`a \in [-1, 1]`):

.. math::
    v_{t+1} = \mathrm{clip}\big(v_t + 0.0015\, \mathrm{clip}(a_t, -1, 1) - 0.0025 \cos(3 x_t),
        -0.07, 0.07\big), \qquad
    x_{t+1} = \mathrm{clip}(x_t + v_{t+1}, -1.2, 0.6)

and :math:`v_{t+1} = 0` when :math:`x_{t+1} = -1.2` and :math:`v_{t+1} < 0` (gymnasium's left
wall). **Right wall** (``right_wall="inelastic"``, the default): also :math:`v_{t+1} = 0` when
:math:`x_{t+1} = 0.6` and :math:`v_{t+1} > 0`. Gymnasium has no rule there because its episode
ends at the goal (0.45) before the wall; chapter 6's trajectories run all ``T`` steps, and
without the rule a car that reaches 0.6 at speed keeps :math:`v = 0.07` while clipped to the
wall (gravity there pushes right), so even full reverse thrust holds it at the wall for about
75 steps; with the rule a push to the left leaves the wall at once. A car that keeps pushing
right stays at one exact state under either rule ((0.6, 0) here, (0.6, 0.07) without it),
which the k-NN entropy sees as duplicate particles (measured: 42 % of one MEPOL policy's
states, ``benchmarks/results/cem_mountaincar.md``). ``right_wall="none"`` keeps the old
behaviour. Start:
:math:`x_0 \sim U(-0.6, -0.4)`, :math:`v_0 = 0`. Reward as gymnasium's:
:math:`-0.1 a_t^2`, plus 100 on reaching the goal (:math:`x \ge 0.45` and
:math:`v \ge` ``goal_velocity``). **Cost** :math:`c_t = 1` when :math:`x_{t+1} <`
``cost_position`` (-0.9), else 0. ``T = 400``, ``d = 0.5``. Reaching the goal ends the
episode only with ``terminate_on_goal=True``; the default (False) keeps every trajectory
``T`` steps long, as state-entropy exploration wants.

**CartPole** (``cartpole``; state :math:`(x, \dot x, \theta, \dot\theta)`, action
:math:`a \in [-1, 1]`, force :math:`F = 10\,\mathrm{clip}(a, -1, 1)`; gymnasium's
discrete actions 0/1 are :math:`a = -1 / +1`). With :math:`m_c = 1, m_p = 0.1,
l = 0.5, g = 9.8, \tau = 0.02`:

.. math::
    \begin{aligned}
    q &= \frac{F + m_p l \dot\theta^2 \sin\theta}{m_c + m_p}, \quad
    \ddot\theta = \frac{g \sin\theta - \cos\theta\, q}
        {l \,(4/3 - m_p \cos^2\theta / (m_c + m_p))}, \quad
    \ddot x = q - \frac{m_p l \ddot\theta \cos\theta}{m_c + m_p}, \\
    x &\leftarrow x + \tau \dot x,\quad \dot x \leftarrow \dot x + \tau \ddot x,\quad
    \theta \leftarrow \theta + \tau \dot\theta,\quad \dot\theta \leftarrow \dot\theta + \tau \ddot\theta.
    \end{aligned}

Start: every state entry :math:`\sim U(-0.05, 0.05)`. Reward 1 per step (gymnasium's).
The episode terminates when :math:`|x| > 2.4` or :math:`|\theta| > 12°`
(``terminate_on_fall=True``, gymnasium's rule). **Cost** :math:`c_t = 1` when
:math:`|x_{t+1}| >` ``cost_x`` (1.5), else 0. ``T = 300``, ``d = 5``.

Eq 6.10 measures the cost of trajectories of ``T`` steps. With termination a 300-step row of
a rollout holds several short episodes (8-11 for a random policy), so chapter 6's loop
(:class:`~torchrl_safe.exploration.CEMTrainer`) measures the cost per ``T``-step row
(``mean_episode_cost(..., per="trajectory")``), not per (30-step) episode.
``terminate_on_fall=False`` gives one episode per row instead (the dynamics are defined
for any angle, the cart then leaves the track's ±2.4). The observation is unbounded (no
``Bounded`` spec), so :class:`~torchrl_safe.transforms.ObservationBoundsNorm` leaves it as is.

Both envs truncate at ``max_episode_steps`` and draw every random number from a generator
seeded by :meth:`set_seed`.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_safe.conventions import COST_KEY
from torchrl_safe.envs.registry import register_env
from torchrl_safe.envs.specs import done_spec
from torchrl_safe.envs.state import TensorEnvState


class _ClassicControlEnv(TensorEnvState, EnvBase):
    """Shared machinery: state tensor, step counter, specs, partial resets."""

    _state_tensors = ("_state", "_steps")

    _has_frame_skip = True
    state_dim: int
    obs_low: tuple
    obs_high: tuple

    def __init__(self, max_episode_steps, cost_limit, batch_size, seed, device):
        if max_episode_steps < 1:
            raise ValueError(f"max_episode_steps={max_episode_steps} is not allowed: it must be >= 1.")
        super().__init__(batch_size=torch.Size(batch_size), device=device)
        self.max_episode_steps = int(max_episode_steps)
        self.cost_limit = float(cost_limit)
        self._rng = torch.Generator(device=self.device)
        self._state = torch.zeros((*self.batch_size, self.state_dim), device=self.device)
        self._steps = torch.zeros(self.batch_size, dtype=torch.long, device=self.device)
        self._make_specs()
        self.set_seed(0 if seed is None else seed)

    def _make_specs(self):
        B = self.batch_size
        self.observation_spec = Composite(
            observation=(
                Unbounded(shape=(*B, self.state_dim), device=self.device) if self.obs_low is None
                else Bounded(torch.tensor(self.obs_low).expand(*B, self.state_dim),
                             torch.tensor(self.obs_high).expand(*B, self.state_dim),
                             shape=(*B, self.state_dim), device=self.device)
            ),
            **{COST_KEY: Bounded(0.0, 1.0, shape=(*B, 1), device=self.device)},
            shape=B,
            device=self.device,
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(*B, 1), device=self.device)
        self.reward_spec = Unbounded(shape=(*B, 1), device=self.device)
        self.full_done_spec = done_spec(B, self.device)

    def _uniform(self, low, high, shape, rows=None):
        return low + (high - low) * self._rand(shape, rows)

    def _initial_state(self, rows: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def _dynamics(self, state, action):  # pragma: no cover - abstract
        """Return (next_state, reward, terminated, cost), all batch-shaped (``action`` unclipped)."""
        raise NotImplementedError

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        reset = None if tensordict is None else tensordict.get("_reset", None)
        mask = torch.ones(self.batch_size, dtype=torch.bool, device=self.device) if reset is None \
            else reset.reshape(self.batch_size)
        self._state = torch.where(mask.unsqueeze(-1), self._initial_state(mask), self._state)
        self._steps = torch.where(mask, torch.zeros_like(self._steps), self._steps)
        zeros = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device)
        return TensorDict(
            {
                "observation": self._state.clone(),
                COST_KEY: torch.zeros((*self.batch_size, 1), device=self.device),
                "done": zeros,
                "terminated": zeros.clone(),
                "truncated": zeros.clone(),
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").reshape(self.batch_size)
        self._state, reward, terminated, cost = self._dynamics(self._state, action)
        self._steps = self._steps + 1
        truncated = (self._steps >= self.max_episode_steps) & ~terminated
        return TensorDict(
            {
                "observation": self._state.clone(),
                "reward": reward.unsqueeze(-1),
                COST_KEY: cost.float().unsqueeze(-1),
                "done": (terminated | truncated).unsqueeze(-1),
                "terminated": terminated.unsqueeze(-1),
                "truncated": truncated.unsqueeze(-1),
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def _set_seed(self, seed: int | None):
        self._rng.manual_seed(int(seed) if seed is not None else torch.seed())


class ConstrainedMountainCarEnv(_ClassicControlEnv):
    """Batched continuous MountainCar with a left-side cost region (module docstring).

    Args:
        cost_position: cost 1 when the car's position is below this (-0.9).
        goal_position: gymnasium's goal position (0.45).
        goal_velocity: gymnasium's goal velocity (0.0).
        terminate_on_goal: end the episode at the goal as gymnasium does (False).
        right_wall: ``"inelastic"`` (velocity zeroed at x = 0.6 like at -1.2) or ``"none"``.
        max_episode_steps: the horizon ``T`` (400).
        cost_limit: the episode cost limit ``d`` (0.5).
    """

    state_dim = 2
    min_position, max_position, max_speed, power = -1.2, 0.6, 0.07, 0.0015
    obs_low = (-1.2, -0.07)
    obs_high = (0.6, 0.07)

    def __init__(
        self,
        cost_position: float = -0.9,
        goal_position: float = 0.45,
        goal_velocity: float = 0.0,
        terminate_on_goal: bool = False,
        right_wall: str = "inelastic",
        max_episode_steps: int = 400,
        cost_limit: float = 0.5,
        batch_size=(1,),
        seed: int | None = None,
        device="cpu",
    ):
        if not self.min_position <= cost_position <= self.max_position:
            raise ValueError(
                f"cost_position={cost_position} is not allowed: it must lie in "
                f"[{self.min_position}, {self.max_position}]."
            )
        self.cost_position = float(cost_position)
        self.goal_position = float(goal_position)
        self.goal_velocity = float(goal_velocity)
        self.terminate_on_goal = bool(terminate_on_goal)
        if right_wall not in ("inelastic", "none"):
            raise ValueError(f"right_wall={right_wall!r} is not allowed; allowed: inelastic, none.")
        self.right_wall = right_wall
        super().__init__(max_episode_steps, cost_limit, batch_size, seed, device)

    def _initial_state(self, rows):
        x = self._uniform(-0.6, -0.4, self.batch_size, rows)
        return torch.stack([x, torch.zeros_like(x)], -1)

    def _dynamics(self, state, action):
        x, v = state.unbind(-1)
        force = action.clamp(-1.0, 1.0)
        v = (v + force * self.power - 0.0025 * torch.cos(3 * x)).clamp(-self.max_speed, self.max_speed)
        x = (x + v).clamp(self.min_position, self.max_position)
        v = torch.where((x == self.min_position) & (v < 0), torch.zeros_like(v), v)
        if self.right_wall == "inelastic":
            v = torch.where((x == self.max_position) & (v > 0), torch.zeros_like(v), v)
        at_goal = (x >= self.goal_position) & (v >= self.goal_velocity)
        reward = 100.0 * at_goal.float() - 0.1 * action**2  # gymnasium penalises the unclipped action
        terminated = at_goal if self.terminate_on_goal else torch.zeros_like(at_goal)
        cost = x < self.cost_position
        return torch.stack([x, v], -1), reward, terminated, cost


class ConstrainedCartPoleEnv(_ClassicControlEnv):
    """Batched continuous-force CartPole with a cart-position cost region (module docstring).

    Args:
        cost_x: cost 1 when ``|x|`` exceeds this (1.5).
        terminate_on_fall: gymnasium's termination at ``|x| > 2.4`` or ``|theta| > 12 deg`` (True).
        max_episode_steps: the horizon ``T`` (300).
        cost_limit: the episode cost limit ``d`` (5).
    """

    state_dim = 4
    gravity, masscart, masspole, length, force_mag, tau = 9.8, 1.0, 0.1, 0.5, 10.0, 0.02
    x_threshold = 2.4
    theta_threshold = 12 * 2 * math.pi / 360
    obs_low = obs_high = None  # unbounded velocities

    def __init__(
        self,
        cost_x: float = 1.5,
        terminate_on_fall: bool = True,
        max_episode_steps: int = 300,
        cost_limit: float = 5.0,
        batch_size=(1,),
        seed: int | None = None,
        device="cpu",
    ):
        if cost_x < 0:
            raise ValueError(f"cost_x={cost_x} is not allowed: it must be >= 0.")
        self.cost_x = float(cost_x)
        self.terminate_on_fall = bool(terminate_on_fall)
        super().__init__(max_episode_steps, cost_limit, batch_size, seed, device)

    def _initial_state(self, rows):
        return self._uniform(-0.05, 0.05, (*self.batch_size, 4), rows)

    def _dynamics(self, state, action):
        x, x_dot, theta, theta_dot = state.unbind(-1)
        total_mass = self.masscart + self.masspole
        polemass_length = self.masspole * self.length
        force = self.force_mag * action.clamp(-1.0, 1.0)
        cos, sin = torch.cos(theta), torch.sin(theta)
        temp = (force + polemass_length * theta_dot**2 * sin) / total_mass
        theta_acc = (self.gravity * sin - cos * temp) / (
            self.length * (4.0 / 3.0 - self.masspole * cos**2 / total_mass)
        )
        x_acc = temp - polemass_length * theta_acc * cos / total_mass
        x = x + self.tau * x_dot
        x_dot = x_dot + self.tau * x_acc
        theta = theta + self.tau * theta_dot
        theta_dot = theta_dot + self.tau * theta_acc
        fell = (x.abs() > self.x_threshold) | (theta.abs() > self.theta_threshold)
        terminated = fell if self.terminate_on_fall else torch.zeros_like(fell)
        reward = torch.ones_like(x)
        cost = x.abs() > self.cost_x
        return torch.stack([x, x_dot, theta, theta_dot], -1), reward, terminated, cost


@register_env("mountaincar", "Constrained continuous MountainCar: cost when x < -0.9, T=400, d=0.5")
def _mountaincar_factory(batch_size, seed, device, **overrides):
    return ConstrainedMountainCarEnv(batch_size=batch_size, seed=seed, device=device, **overrides)


@register_env("cartpole", "Constrained continuous CartPole: cost when |x| > 1.5, T=300, d=5")
def _cartpole_factory(batch_size, seed, device, **overrides):
    return ConstrainedCartPoleEnv(batch_size=batch_size, seed=seed, device=device, **overrides)
