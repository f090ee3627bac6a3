"""The off-policy training loop shared by the recipes.

One straight data path: env -> ``Collector`` -> replay buffer -> loss -> optimizer, with a
target-network update after every gradient step, logging, periodic evaluation and
checkpoints on the side::

    for batch in collector:                      # frames_per_batch env steps
        replay.extend(batch)
        if ready: for _ in range(updates_per_batch):
            losses = loss(replay.sample()); sum(losses).backward(); optimizer.step(); soft_update.step()
        log / evaluate / checkpoint when due

Resuming restores networks, optimizer, loss weights, replay buffer, counters, RNG and the
log, then collects only the frames still missing. Checkpoints are taken at batch boundaries
and also hold the training env's full state (:func:`~torchrl_safe.envs.state.env_state`), the
collector's carried-over tensordict (the last ``next`` observation it continues from, with the
episode sums and trajectory ids) and its counters: a resumed run is then the uninterrupted run,
bit for bit on CPU. An env whose state cannot be saved (a third-party env) is rebuilt with a new
seed instead (``seed + 7919 * resumes``), with a warning that the run will differ.
"""

from __future__ import annotations

import warnings
from collections import deque
from dataclasses import dataclass, field
from typing import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import Collector
from torchrl.envs import EnvBase
from tqdm import tqdm

from torchrl_safe.conventions import EPISODE_COST_KEY
from torchrl_safe.envs.state import env_state, set_env_state, supports_state
from torchrl_safe.training.checkpoint import Checkpointer, CheckpointError, maybe_kill_for_test, set_rng_state
from torchrl_safe.training.guard import FiniteGuard
from torchrl_safe.training.run_log import RunLogger


@dataclass
class Schedule:
    """When to collect, update, log, evaluate and checkpoint (all in env frames)."""

    total_frames: int
    frames_per_batch: int = 100
    updates_per_batch: int = 100
    batch_size: int = 256
    init_random_frames: int = 500
    update_after: int = 500
    log_every: int = 1000
    eval_every: int = 0
    checkpoint_every: int = 5000

    @classmethod
    def from_config(cls, total_frames: int, schedule_cfg) -> "Schedule":
        keys = set(cls.__dataclass_fields__) - {"total_frames"}
        return cls(total_frames=int(total_frames), **{k: int(schedule_cfg[k]) for k in keys if k in schedule_cfg})


def sum_losses(losses: TensorDictBase) -> torch.Tensor:
    """The trainer convention: every entry whose name starts with ``loss`` is summed."""
    return sum(v for k, v in losses.items() if k.startswith("loss"))


@dataclass
class OffPolicyTrainer:
    """Train ``loss`` from data that ``policy`` collects in ``make_env(seed)``.

    Args:
        make_env: builds the training env from a seed (called again on resume with the same
            seed, then restored to its saved state; an env that cannot be saved gets a new seed).
        policy: the module the collector runs (the actor, or e.g. a guide/student switch).
        loss: a LossModule whose ``loss*`` outputs are summed.
        optimizer, target_updater: updated after every gradient step.
        replay: a replay buffer with ``extend``, ``sample`` and ``__len__`` (or ``ready``).
        schedule: see :class:`Schedule`.
        run_dir: where logs and the checkpoint go.
        seed: the run's seed.
        logger: a :class:`RunLogger`.
        evaluate: optional ``evaluate(episodes) -> dict`` run every ``eval_every`` frames.
        eval_episodes: episodes of each periodic evaluation.
        extra_state: more objects with ``state_dict``/``load_state_dict`` to checkpoint.
        progress: show a tqdm bar.
        postfix: loss-output keys shown in the bar, as ``{label: key}``.
    """

    make_env: Callable[[int], EnvBase]
    policy: Callable
    loss: torch.nn.Module
    optimizer: torch.optim.Optimizer
    target_updater: object
    replay: object
    schedule: Schedule
    run_dir: str
    seed: int
    logger: RunLogger
    evaluate: Callable[[int], dict] | None = None
    eval_episodes: int = 10
    extra_state: dict = field(default_factory=dict)
    progress: bool = True
    postfix: dict = field(default_factory=lambda: {"ω": "safety_weight"})

    def __post_init__(self):
        self.checkpointer = Checkpointer(self.run_dir)
        # Stops at the first non-finite loss, gradient or weight (see torchrl_safe.training.guard).
        self.guard = FiniteGuard(self.loss, lambda: self.good_checkpoint)
        self.good_checkpoint = None  # the checkpoint this run wrote or resumed from (a stale file is not one)
        self.frames = 0
        self.updates = 0
        self.resumes = 0
        self.recent_returns: deque = deque(maxlen=20)
        self.recent_costs: deque = deque(maxlen=20)
        self.episodes = 0
        self._env = None
        self._collector = None
        self._resume_state: dict | None = None

    # -- checkpoints ---------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "frames": self.frames,
            "updates": self.updates,
            "resumes": self.resumes,
            "episodes": self.episodes,
            "recent_returns": list(self.recent_returns),
            "recent_costs": list(self.recent_costs),
            "loss": self.loss.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "replay": self.replay.state_dict(),
            "extra": {k: v.state_dict() for k, v in self.extra_state.items()},
            "env": env_state(self._env) if self._env is not None else None,
            "collector": self._collector_state(),
        }

    def _collector_state(self) -> dict | None:
        c = self._collector
        if c is None:
            return None
        full = c.state_dict()
        state = {k: full[k] for k in ("frames", "iter", "traj_pool", "collector_progress") if k in full}
        carrier = c._carrier
        state["carrier"] = {"data": carrier.to_dict(), "batch_size": list(carrier.batch_size)}
        return state

    def _restore_collector(self, collector, state: dict) -> None:
        """Continue ``collector`` (just built on the restored env) from a saved batch boundary."""
        collector.load_state_dict({k: v for k, v in state.items() if k != "carrier"}, strict=False)
        carrier = collector._carrier
        saved = TensorDict(state["carrier"]["data"], batch_size=state["carrier"]["batch_size"],
                           device=carrier.device)
        missing = set(carrier.keys(True, True)) - set(saved.keys(True, True))  # (saved also has the last action)
        if missing:
            raise ValueError("the checkpoint's collector state does not fit this env (other env settings?): "
                             f"it lacks {sorted(map(str, missing))}.")
        collector._carrier = saved
        if "traj_pool" in state:  # load_state_dict drew fresh trajectory ids: undo that
            collector._traj_pool.load_state_dict(state["traj_pool"])

    def save_checkpoint(self):
        self.guard.check_weights(self.frames, self.updates)
        self.good_checkpoint = self.checkpointer.save(self.state_dict())
        return self.good_checkpoint

    def load_checkpoint(self) -> int:
        """Restore the last checkpoint; returns its frame count."""
        state = self.checkpointer.load()
        self._resume_state = state
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.replay.load_state_dict(state["replay"])
        for k, v in self.extra_state.items():
            v.load_state_dict(state["extra"][k])
        self.frames, self.updates = state["frames"], state["updates"]
        self.resumes = state["resumes"] + 1
        self.episodes = state["episodes"]
        self.recent_returns.extend(state["recent_returns"])
        self.recent_costs.extend(state["recent_costs"])
        return self.frames

    # -- loop ------------------------------------------------------------------------------
    def _ready(self) -> bool:
        ready = getattr(self.replay, "ready", None)
        if callable(ready):
            return bool(ready())
        return len(self.replay) >= self.schedule.batch_size

    def _record_episodes(self, batch: TensorDictBase) -> None:
        nxt = batch.get("next")
        done = nxt.get("done").reshape(-1)
        if not bool(done.any()):
            return
        ret = nxt.get("episode_reward", None)
        cost = nxt.get(EPISODE_COST_KEY, None)
        if ret is not None:
            self.recent_returns.extend(ret.reshape(done.shape[0], -1).sum(-1)[done].tolist())
        if cost is not None:
            self.recent_costs.extend(cost.reshape(done.shape[0], -1).sum(-1)[done].tolist())
        self.episodes += int(done.sum())

    def _update(self) -> dict:
        totals: dict[str, torch.Tensor] = {}
        for _ in range(self.schedule.updates_per_batch):
            sample = self.replay.sample()
            losses = self.loss(sample)
            total = sum_losses(losses)
            self.guard.check_loss(total, losses, self.frames, self.updates + 1)
            self.optimizer.zero_grad(set_to_none=True)
            total.backward()
            self.guard.check_gradients(self.frames, self.updates + 1)
            self.optimizer.step()
            self.target_updater.step()
            self.updates += 1
            for k, v in losses.items():
                v = v.detach()
                totals[k] = totals[k] + v if k in totals else v
        n = max(1, self.schedule.updates_per_batch)
        return {k: (v / n).item() for k, v in totals.items()}

    def train(self, resume: bool = False) -> "OffPolicyTrainer":
        collector = self.open(resume)
        if collector is None:
            return self
        try:
            for batch in collector:
                self.collect(batch)
                window = self._update() if self.update_due() else None
                self.after_update(window)
            self.save_checkpoint()  # while the collector is alive: its state is part of the checkpoint
        finally:
            self.close()
        return self

    # -- the loop's steps (also driven by a VectorizedOffPolicyTrainer for S runs at once) --------
    def open(self, resume: bool = False):
        """Load the checkpoint (``resume``), build the env and the collector; ``None`` if nothing is left to do."""
        if resume:
            self.load_checkpoint()
            self.good_checkpoint = self.checkpointer.path
        return self.start_collector()

    def start_collector(self, make_env: Callable | None = None, policy: Callable | None = None, runs: int = 1,
                        random_frames: bool = True):
        """Build the env and the collector for the frames still missing (``None`` if none are).

        ``make_env``, ``policy`` and ``runs`` build the collector of ``runs`` runs in one batched env instead
        (a :class:`~torchrl_safe.training.vectorized.VectorizedOffPolicyTrainer`): its frame counts are
        ``runs`` times this run's. ``random_frames=False``: the collector draws no random first frames (the
        policy does).
        """
        s = self.schedule
        make_env = make_env or self.make_env
        policy = policy or self.policy
        remaining = s.total_frames - self.frames
        if remaining <= 0:
            return None
        saved = self._resume_state
        exact = saved is not None and saved.get("env") is not None and saved.get("collector") is not None
        if saved is not None and not exact:
            warnings.warn(
                f"{self.run_dir}: the checkpoint holds no env/collector state (the env cannot be saved), so the "
                f"resumed run uses a freshly seeded env (seed {self.seed} + 7919 * {self.resumes}) and will differ "
                "from an uninterrupted run.", stacklevel=2)
        env = make_env(self.seed if saved is None or exact else self.seed + 7919 * self.resumes)
        if not supports_state(env):
            warnings.warn(f"{type(env).__name__} cannot save its state: a resumed run will not be exact.",
                          stacklevel=2)
        if exact:  # the same collector as the interrupted run, continued from its last batch boundary
            collector = Collector(env, policy, frames_per_batch=runs * s.frames_per_batch,
                                  total_frames=runs * s.total_frames,
                                  init_random_frames=runs * s.init_random_frames if random_frames else 0,
                                  auto_register_policy_transforms=False)
            try:
                set_env_state(env, saved["env"])
                self._restore_collector(collector, saved["collector"])
            except (ValueError, KeyError, RuntimeError) as err:
                collector.shutdown()
                raise CheckpointError(
                    f"{self.checkpointer.path}: its env/collector state does not fit the env built from the current "
                    f"settings ({err}); resume with the settings of the run that wrote it.") from None
            set_rng_state(saved["rng"])  # building the collector drew random numbers
        else:
            collector = Collector(
                env,
                policy,
                frames_per_batch=runs * s.frames_per_batch,
                total_frames=runs * remaining,
                init_random_frames=runs * max(0, s.init_random_frames - self.frames) if random_frames else 0,
                # the env is built with what the policy reads; torchrl 0.15 would warn that 0.16 appends an
                # InitTracker to any module policy's env (the SaGui switch adds its own, add_switch_state)
                auto_register_policy_transforms=False,
            )
        self._env, self._collector = env, collector
        self._resume_state = None
        self.begin()
        return collector

    def begin(self) -> None:
        """Start the progress bar and the log/eval/checkpoint counters (the collector is built)."""
        s = self.schedule
        self._bar = tqdm(total=s.total_frames, initial=self.frames, disable=not self.progress, dynamic_ncols=True,
                         desc="train")
        self._last_log = self.frames // s.log_every
        self._last_eval = self.frames // s.eval_every if s.eval_every else 0
        self._last_ckpt = self.frames // s.checkpoint_every if s.checkpoint_every else 0
        self._window: dict[str, float] = {}

    def collect(self, batch: TensorDictBase) -> None:
        """Count, store and record one collected batch."""
        n = batch.numel()
        self.frames += n
        self._bar.update(n)
        self.replay.extend(batch.reshape(-1))
        self._record_episodes(batch)

    def update_due(self) -> bool:
        return self.frames >= self.schedule.update_after and self._ready()

    def checkpoint_due(self) -> bool:
        """Whether :meth:`after_update` will write a checkpoint at the current frame count."""
        s = self.schedule
        return bool(s.checkpoint_every) and self.frames // s.checkpoint_every > self._last_ckpt

    def after_update(self, window: dict | None) -> None:
        """Log, evaluate and checkpoint when due (``window``: the update phase's mean losses, or None)."""
        s = self.schedule
        if window is not None:
            self._window = window
        if self.frames // s.log_every > self._last_log or self.frames >= s.total_frames:
            self._last_log = self.frames // s.log_every
            self._log(self._window)
            self._bar.set_postfix(self._postfix(self._window), refresh=False)
        if s.eval_every and self.evaluate is not None and self.frames // s.eval_every > self._last_eval:
            self._last_eval = self.frames // s.eval_every
            metrics = self.evaluate(self.eval_episodes)
            self.logger.log(self.frames, {f"eval/{k}": v for k, v in metrics.items()})
        if self.checkpoint_due():
            self._last_ckpt = self.frames // s.checkpoint_every
            self.save_checkpoint()
        maybe_kill_for_test(self.frames)

    def close(self) -> None:
        if self._collector is not None:
            self._collector.shutdown()
        bar = getattr(self, "_bar", None)
        if bar is not None:
            bar.close()
        self._env = self._collector = None

    def _episode_stats(self) -> dict:
        mean = lambda xs: sum(xs) / len(xs) if xs else float("nan")  # noqa: E731
        return {
            "train/episode_return": mean(self.recent_returns),
            "train/episode_cost": mean(self.recent_costs),
            "train/episodes": float(self.episodes),
            "train/updates": float(self.updates),
        }

    def _log(self, window: dict) -> None:
        self.logger.log(self.frames, {**self._episode_stats(), **{f"train/{k}": v for k, v in window.items()}})

    def _postfix(self, window: dict) -> dict:
        stats = self._episode_stats()
        out = {"return": f"{stats['train/episode_return']:.2f}", "cost": f"{stats['train/episode_cost']:.2f}"}
        for label, key in self.postfix.items():
            if key in window:
                out[label] = f"{window[key]:.3f}"
        return out
