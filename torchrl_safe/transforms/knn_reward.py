r"""A k-NN state-entropy intrinsic reward (SAC-Lag-IR's reward, section 6.4.1).

.. math::
    r^{\mathrm{int}}_t = \ln\big(\|s_{t+1} - s_{t+1}^{k\text{-NN}}\|_2 + 1\big)

where :math:`s^{k\text{-NN}}` is the k-th nearest neighbour of the new state among a window
of the most recent states (a FIFO memory shared by the env's worlds, after Seo et al.
2021; with ``blocks`` each block of worlds has its own, for the runs of a vectorized group).
States far from what was visited recently earn more. The memory holds the states
seen before the current step, so a state never finds itself; with fewer than ``k`` states
remembered, the farthest remembered one is used, and an empty memory gives 0.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_safe.estimators.knn import FeatureSelector, select_features

INTRINSIC_REWARD_KEY = "intrinsic_reward"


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
