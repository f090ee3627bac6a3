r"""A k-NN state-entropy intrinsic reward (SAC-Lag-IR's reward, section 6.4.1).

.. math::
    r^{\mathrm{int}}_t = \ln\big(\|s_{t+1} - s_{t+1}^{k\text{-NN}}\|_2 + 1\big)

The text gives the formula and says the reward is "inspired by the off-policy version" of Seo et al.
(2021), not which set of states the neighbour is drawn from. Two readings, one class each:

* :class:`KNNIntrinsicReward` (an env transform, the library's default): :math:`s^{k\text{-NN}}` is the
  k-th nearest neighbour of the new state among a window of the most recent states (a FIFO memory
  shared by the env's worlds; with ``blocks`` each block of worlds has its own, for the runs of a
  vectorized group), scored once when the step is collected and stored with the transition. States far
  from what was visited recently earn more. The memory holds the states seen before the current step,
  so a state never finds itself; with fewer than ``k`` states remembered, the farthest remembered one is
  used, and an empty memory gives 0.
* :class:`BatchKNNReward` (a replay-buffer transform, Seo et al.'s off-policy form): the neighbour is
  drawn from the other rows of each sampled minibatch, and the reward is computed afresh every time a
  transition is sampled, so it follows the replay's current spread of states rather than the recent
  visits. Hand-written: torchrl has neither form.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_safe.estimators.knn import FeatureSelector, select_features

INTRINSIC_REWARD_KEY = "intrinsic_reward"
KNN_STATE_KEY = "knn_state"
"""Where an env keeps the states :class:`BatchKNNReward` scores, in env units, when the policy's input is normalised
in place (``recipes/cem.py`` copies the particle entry there)."""


class KNNIntrinsicReward(Transform):
    """Writes :math:`\\ln(\\|s - s^{kNN}\\|_2 + 1)` at ``out_key`` and optionally adds it to the reward.

    Args:
        in_key: the state entry (``"observation"``; e.g. ``"agent_pos"`` for BasicNav).
        out_key: where the intrinsic reward goes (``"intrinsic_reward"``, ``[*B, 1]``, declared
            in the observation spec like the cost, so reward-only tools are unaffected).
        k: which neighbour (the k-th nearest) measures novelty (10).
        window: how many recent states are remembered (10 000).
        features: optional feature selector applied to the state (indices, slice, callable).
        add_to_reward: also add ``scale * r_int`` to the env reward.
        scale: the weight of the intrinsic reward when added.
        reward_key: the reward entry to add to.
        blocks: split the env's worlds (the flattened batch) into this many equal blocks of rows,
            each with its own memory: block ``s`` then scores and remembers what the same transform
            on an env of its worlds alone would (the runs of a ``seeds=[...]`` group share one env, run
            ``s`` on block ``s``). 1: one memory for all worlds.

    The memory is a buffer of the module (it follows ``state_dict``); :meth:`forward` scores
    stored transitions against it without changing it, for offline use.
    """

    def __init__(
        self,
        in_key="observation",
        out_key=INTRINSIC_REWARD_KEY,
        k: int = 10,
        window: int = 10_000,
        features: FeatureSelector = None,
        add_to_reward: bool = False,
        scale: float = 1.0,
        reward_key="reward",
        blocks: int = 1,
    ):
        if not isinstance(k, int) or k < 1:
            raise ValueError(f"k={k} is not allowed: it must be a positive integer.")
        if not isinstance(window, int) or window < k:
            raise ValueError(f"window={window} is not allowed: it must be an integer >= k={k}.")
        if isinstance(blocks, bool) or not isinstance(blocks, int) or blocks < 1:
            raise ValueError(f"blocks={blocks!r} is not allowed: it must be a positive integer.")
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.k = k
        self.window = window
        self.features = features
        self.add_to_reward = add_to_reward
        self.scale = float(scale)
        self.reward_key = reward_key
        self.blocks = blocks
        # one memory: [window, p] and scalar counters; blocks > 1: [blocks, window, p] and [blocks]
        shape = () if blocks == 1 else (blocks,)
        self.register_buffer("memory", torch.empty(0))
        self.register_buffer("count", torch.zeros(shape, dtype=torch.long))
        self.register_buffer("cursor", torch.zeros(shape, dtype=torch.long))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        memory = state_dict.get(prefix + "memory")
        if memory is not None and memory.shape != self.memory.shape:
            self.memory = torch.zeros_like(memory)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    # -- the reward ------------------------------------------------------------------
    def _states(self, td: TensorDictBase, key) -> tuple[torch.Tensor, torch.Size]:
        state = td.get(key)
        batch = td.batch_size
        x = select_features(state, self.features).reshape(batch.numel(), -1).float()
        return x, batch

    def score(self, x: torch.Tensor) -> torch.Tensor:
        """Intrinsic reward of each row of ``x`` (``[n, p]``; block ``s``: its ``s``-th ``n / blocks`` rows) against
        the memory (``[n]``)."""
        return torch.cat([self._score_block(part, b) for b, part in enumerate(self._split(x))])

    @torch.no_grad()
    def remember(self, x: torch.Tensor):
        """Push the rows of ``x`` into the FIFO memory (block ``s``'s rows into its own)."""
        x = x.detach()
        if self.memory.numel() == 0:
            shape = (self.window, x.shape[-1]) if self.blocks == 1 else (self.blocks, self.window, x.shape[-1])
            self.memory = torch.zeros(shape, device=x.device)
        if x.shape[-1] != self.memory.shape[-1]:
            raise ValueError(f"state dimension {x.shape[-1]} does not match the memory's {self.memory.shape[-1]}.")
        for b, part in enumerate(self._split(x)):
            self._remember_block(part, b)

    def _split(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        if x.shape[0] % self.blocks:
            raise ValueError(f"KNNIntrinsicReward(blocks={self.blocks}): {x.shape[0]} rows do not split into "
                             f"{self.blocks} equal blocks (one per run of the env's worlds).")
        return x.split(x.shape[0] // self.blocks) if self.blocks > 1 else (x,)

    def _block(self, b: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Block ``b``'s memory ``[window, p]`` and its count and cursor (views)."""
        if self.blocks == 1:
            return self.memory, self.count, self.cursor
        return self.memory[b] if self.memory.numel() else self.memory, self.count[b], self.cursor[b]

    def _score_block(self, x: torch.Tensor, b: int) -> torch.Tensor:
        memory, count, _ = self._block(b)
        m = int(count)
        if m == 0:
            return torch.zeros(x.shape[0], device=x.device)
        memory = memory[:m].to(x.device)
        kk = min(self.k, m)
        d = torch.cdist(x, memory, compute_mode="donot_use_mm_for_euclid_dist")
        kth = d.topk(kk, dim=-1, largest=False).values[:, -1]
        return torch.log1p(kth)

    def _remember_block(self, x: torch.Tensor, b: int) -> None:
        memory, count, cursor = self._block(b)
        x = x[-self.window:]
        n = x.shape[0]
        pos = (int(cursor) + torch.arange(n, device=x.device)) % self.window
        memory[pos] = x.to(memory.device)
        cursor.fill_((int(cursor) + n) % self.window)
        count.fill_(min(self.window, int(count) + n))

    def _write(self, td: TensorDictBase, r: torch.Tensor, batch) -> None:
        r = r.reshape(*batch, 1)
        td.set(self.out_keys[0], r)
        if self.add_to_reward:
            reward = td.get(self.reward_key)
            td.set(self.reward_key, reward + self.scale * r.to(reward.dtype))

    # -- Transform API -------------------------------------------------------------
    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        x, batch = self._states(next_tensordict, self.in_keys[0])
        with torch.no_grad():
            r = self.score(x)
        self.remember(x)
        self._write(next_tensordict, r, batch)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        tensordict_reset.set(
            self.out_keys[0], torch.zeros((*tensordict_reset.batch_size, 1), device=tensordict_reset.device)
        )
        return tensordict_reset

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Score stored transitions (``("next", in_key)``) against the memory, leaving it unchanged."""
        nxt = tensordict.get("next")
        x, batch = self._states(nxt, self.in_keys[0])
        with torch.no_grad():
            r = self.score(x)
        self._write(nxt, r, batch)
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        if self.in_keys[0] not in observation_spec.keys(True, True):
            raise KeyError(
                f"KNNIntrinsicReward: the env has no {self.in_keys[0]!r} observation; "
                f"available: {list(observation_spec.keys(True, True))}."
            )
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=(*observation_spec.shape, 1), dtype=torch.float32, device=observation_spec.device
        )
        return observation_spec


class BatchKNNReward(Transform):
    """A replay-buffer transform: each sampled transition's reward gains :math:`\\ln(\\|s'_i - s'^{kNN}_i\\|_2 + 1)`,
    :math:`s'^{kNN}_i` the k-th nearest of the *other* next states of the same sampled batch (Seo et al. 2021's
    off-policy form; see the module docstring).

    Use it as ``TensorDictReplayBuffer(..., transform=BatchKNNReward(...))`` (or ``rb.append_transform``): the
    storage keeps the env's reward; every :meth:`~torchrl.data.ReplayBuffer.sample` gets the bonus of its own batch.

    Args:
        in_key: the state entry, read at ``("next", in_key)`` (``"observation"``; ``"agent_pos"`` for BasicNav).
        out_key: the bonus is also written at ``("next", out_key)`` (``"intrinsic_reward"``, ``[*B, 1]``).
        k: which neighbour (the k-th nearest other row; 3, Seo et al.'s); a batch needs more than ``k`` rows.
        features: optional feature selector applied to the state (indices, slice, callable).
        add_to_reward: add ``scale * r_int`` to ``("next", reward_key)``.
        scale: the weight of the bonus.
        reward_key: the reward entry to add to.

    The neighbour set is the last batch dimension: a ``[S, B]`` batch (one row of ``B`` per run) scores each run's
    ``B`` rows among themselves.
    """

    def __init__(self, in_key="observation", out_key=INTRINSIC_REWARD_KEY, k: int = 3,
                 features: FeatureSelector = None, add_to_reward: bool = True, scale: float = 1.0,
                 reward_key="reward"):
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ValueError(f"k={k!r} is not allowed: it must be a positive integer.")
        super().__init__(in_keys=[("next", in_key)], out_keys=[("next", out_key)])
        self.k = k
        self.features = features
        self.add_to_reward = add_to_reward
        self.scale = float(scale)
        self.reward_key = ("next", reward_key)

    @torch.no_grad()
    def score(self, x: torch.Tensor) -> torch.Tensor:
        """``[*L, B]`` bonuses of the rows of ``x`` (``[*L, B, p]``) among their own ``B``."""
        n = x.shape[-2]
        if n <= self.k:
            raise ValueError(f"BatchKNNReward(k={self.k}): a batch of {n} rows has no {self.k}-th nearest other row; "
                             f"sample more than k rows.")
        d = torch.cdist(x, x, compute_mode="donot_use_mm_for_euclid_dist")
        # each row's distance to itself (0) is the smallest, so the k-th other row is the (k+1)-th smallest
        kth = d.topk(self.k + 1, dim=-1, largest=False).values[..., -1]
        return torch.log1p(kth)

    def intrinsic_reward(self, state: torch.Tensor) -> torch.Tensor:
        """``[*L, B, 1]``: the unscaled bonus of each row of ``state`` (``[*L, B, p]``, the batch's next states)."""
        return self.score(select_features(state, self.features).float()).unsqueeze(-1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        if len(batch) == 0:
            raise ValueError("BatchKNNReward scores a batch of transitions; got a tensordict without batch dims.")
        r = self.intrinsic_reward(tensordict.get(self.in_keys[0]).reshape(*batch, -1))
        tensordict.set(self.out_keys[0], r)
        if self.add_to_reward:
            reward = tensordict.get(self.reward_key)
            tensordict.set(self.reward_key, reward + self.scale * r.to(reward.dtype))
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        raise RuntimeError("BatchKNNReward is a replay-buffer transform (it scores sampled batches), not an env's; "
                           "in an env, use KNNIntrinsicReward.")
