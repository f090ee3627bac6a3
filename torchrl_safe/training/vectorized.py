"""S off-policy runs in one process: per-run trainers, one batched update (issue 16).

:class:`VectorizedOffPolicyTrainer` drives ``S`` :class:`~torchrl_safe.training.OffPolicyTrainer` s in
lockstep: each run keeps its own env, collector, replay buffer, counters, log, checkpoint and
evaluation; the gradient steps of all runs are one :class:`~torchrl_safe.objectives.VectorizedWCSAC`
update on the ``S`` sampled batches stacked to ``[S, B]``. The stacked parameters are the truth while
training; the actors are copied into the runs' modules after every update phase (collection uses them)
and everything (networks, targets, weights, each run's Adam moments) before a checkpoint or an
evaluation, so each run's ``checkpoint.pt`` is the checkpoint of a single run.

With ``make_batched_env`` (what ``recipes/wcsac.py seeds=[...]`` uses) the runs collect in one env of batch
``[S * B]`` (run ``s`` on rows ``s*B ..``) through :class:`~torchrl_safe.objectives.vectorized.GroupSampler`
(the group's stacked actors), or with ``run_policies`` through each run's own collection policy
(:class:`RunSplitPolicy`: SaGui's guide/student switch, whose state is per run); without it each run collects in
its own env built with its own seed, one run after the other.

Random streams (``generators``, one ``torch.Generator`` per run; :func:`capture_stream` makes one right after
a run is built, continuing the global stream its seed started): run ``s``'s rows of the batched env draw from
a stream seeded with its seed (:func:`~torchrl_safe.envs.state.seed_blocks`), and its collection actions
(the random first frames included), replay indices, loss noise, periodic evaluations and checkpointed RNG
state come from ``generators[s]``, drawn with the shapes and in the order a single run draws them from the
global generator. A run of a group therefore continues the streams of the single run with its seed whatever
else shares the process (tested: the per-run ``progress.csv`` and ``eval.json`` of ``seeds=[5, 0]`` on the Spy
game equal those of ``seed=5`` and ``seed=0`` to 1e-4; on PointGoal, where MuJoCo's contacts amplify the float
rounding of the batched products, each equals its one-run group's to 1e-2). Without ``generators`` the group draws
from the process's generator (one stream; each run is distributed like its single run, not the same numbers)
and the batched env is seeded with the first run's seed. The non-finite guard checks each
run's summed loss after the batched step (a single run checks before it): a non-finite run stops the group
with the run's own message, its last good checkpoint intact.

Resume: every run continues from its own checkpoint; all of them must be at the same frame count
(they are written at the same batch boundary, one after the other; before overwriting, the previous
checkpoint of each run is kept as ``checkpoint.prev.pt`` so that a kill between two runs' writes leaves
a common frame count to continue from).

:func:`run_configs` turns a recipe config with ``seeds=[...]`` (and optional per-run ``alpha`` /
``cost_limit`` lists) into the per-run configs and per-run directories laid out as a Hydra multirun's
(``<run_dir>/<override dirname>/.hydra/{config,overrides}.yaml``), so ``recipes/aggregate.py
sweep_dir=<run_dir>`` summarises them unchanged.
"""

from __future__ import annotations

import contextlib
import functools
import os
from pathlib import Path
from typing import Sequence

import torch
from omegaconf import OmegaConf
from tensordict import is_tensor_collection
from tensordict.nn import TensorDictModuleBase

from torchrl_safe.envs.state import seed_blocks
from torchrl_safe.io import atomic_write_text
from torchrl_safe.training.checkpoint import CHECKPOINT_NAME, CheckpointError, read_checkpoint, set_rng_state
from torchrl_safe.training.config import ConfigError
from torchrl_safe.training.hydra_support import run_name
from torchrl_safe.training.off_policy import OffPolicyTrainer

PER_RUN_KEYS = ("alpha", "cost_limit")
"""Settings that may be a list with one value per run (the maths is per run)."""
PREVIOUS_NAME = "checkpoint.prev.pt"
# conf/wcsac.yaml's hydra.job.config.override_dirname.exclude_keys (the recipe passes the live value)
_EXCLUDED = ("resume", "eval_episodes", "logger", "threads")


def capture_stream() -> torch.Generator:
    """A generator continuing the process's torch stream from here (call it right after building a run)."""
    g = torch.Generator()
    g.set_state(torch.get_rng_state())
    return g


@contextlib.contextmanager
def run_stream(generator: torch.Generator):
    """Run the block with the process's torch generator swapped for ``generator`` (which keeps what is drawn)."""
    outer = torch.get_rng_state()
    torch.set_rng_state(generator.get_state())
    try:
        yield generator
    finally:
        generator.set_state(torch.get_rng_state())
        torch.set_rng_state(outer)


def _in_stream(generator: torch.Generator, fn):
    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with run_stream(generator):
            return fn(*args, **kwargs)

    return wrapped


class RunSplitPolicy(TensorDictModuleBase):
    """Collection in one batched env ``[S * B]`` with one policy per run: run ``s``'s policy acts on rows
    ``s*B .. (s+1)*B - 1``, drawing from ``generators[s]`` when given (what a single run draws from the global
    generator). For policies with per-run state the group cannot stack (SaGui's guide/student switch); plain actors
    are faster through :class:`~torchrl_safe.objectives.vectorized.GroupSampler`."""

    def __init__(self, policies: Sequence, generators: Sequence[torch.Generator] | None = None):
        super().__init__()
        if not policies:
            raise ValueError("RunSplitPolicy: needs one policy per run.")
        self.policies = list(policies)  # a plain list: each run's module is its own (its checkpoint holds it)
        self.generators = None if generators is None else list(generators)
        if self.generators is not None and len(self.generators) != len(self.policies):
            raise ValueError(f"RunSplitPolicy: {len(self.generators)} generators for {len(self.policies)} policies.")
        self.in_keys = list(policies[0].in_keys)
        self.out_keys = list(policies[0].out_keys)

    def forward(self, tensordict):
        S = len(self.policies)
        n = tensordict.batch_size[0] // S
        blocks = tensordict.select(*self.in_keys, strict=False).split(n, 0)  # run s's rows (views)
        outs = []
        for s, policy in enumerate(self.policies):
            with run_stream(self.generators[s]) if self.generators is not None else contextlib.nullcontext():
                outs.append(policy(blocks[s]))
        for key in self.out_keys:
            if key in outs[0].keys(True, True):
                tensordict.set(key, torch.cat([o.get(key) for o in outs], 0))
        return tensordict


def _plain(value):
    return OmegaConf.to_container(value, resolve=True) if OmegaConf.is_config(value) else value


def validate_seeds(cfg, per_run: Sequence[str] = PER_RUN_KEYS, algos: Sequence[str] = ("sac_lag",)) -> list[int] | None:
    """Check ``seeds`` and the per-run lists (``per_run`` keys; raises :class:`ConfigError`); returns the seeds
    or None. ``algos``: the ``algo.name`` s the recipe trains as a vectorized group (WCSAC / SAC-Lag losses)."""
    seeds = _plain(cfg.get("seeds"))
    lists = {k: _plain(cfg.get(k)) for k in per_run if isinstance(_plain(cfg.get(k)), list)}
    if seeds is None:
        if lists:
            key, value = next(iter(lists.items()))
            raise ConfigError(f"{key}={value} is not allowed: a list gives one value per run, which needs "
                              f"seeds=[...] (e.g. seeds=[0,1,2] {key}=[...] with 3 entries); otherwise give one number.")
        return None
    if (not isinstance(seeds, list) or not seeds
            or any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in seeds)):
        raise ConfigError(f"seeds={seeds!r} is not allowed: it must be a non-empty list of non-negative integers, "
                          "e.g. seeds=[0,1,2,3,4] (or null for one run with seed=...).")
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"seeds={seeds} is not allowed: the seeds must differ (each names its run's directory).")
    for key, value in lists.items():
        if len(value) != len(seeds):
            raise ConfigError(f"{key}={value} is not allowed: it has {len(value)} entries for {len(seeds)} seeds "
                              f"{seeds}; give one value per seed, or one number for all.")
    if cfg["algo"]["name"] not in algos:
        raise ConfigError(f"seeds={seeds} is not allowed with algo={cfg['algo']['name']}: the vectorized runs are "
                          f"WCSAC / SAC-Lag runs (algo={' or '.join(algos)}); run other algorithms as a Hydra sweep "
                          "(-m seed=...).")
    if cfg["critic"]["name"] == "iqn" and list(_plain(cfg["critic"].get("head_hidden_sizes", [])) or []):
        raise ConfigError(f"critic.head_hidden_sizes={_plain(cfg['critic']['head_hidden_sizes'])} is not allowed "
                          "with seeds=[...]: the vectorized quantile critic needs a linear head "
                          "(critic.head_hidden_sizes=[]); run a Hydra sweep (-m seed=...) for this network.")
    return seeds


def _override_key(override: str) -> str:
    return override.split("=", 1)[0].lstrip("+~")


def _format(value) -> str:
    return OmegaConf.to_yaml(OmegaConf.create({"v": value})).strip()[3:] if isinstance(value, (list, dict)) \
        else str(value)


def run_configs(cfg, task_overrides: Sequence[str], run_dir, exclude_keys: Sequence[str] = _EXCLUDED,
                per_run: Sequence[str] = PER_RUN_KEYS) -> list[tuple[object, Path, list[str]]]:
    """``[(config, directory, overrides)]`` of each run of a ``seeds=[...]`` launch.

    Run ``s`` has ``seed`` = its seed, ``seeds = None`` and the ``s``-th entry of each per-run list;
    its overrides are the launch's with ``seeds=...`` replaced by ``seed=<s>`` (and the lists by their
    entries), and its directory is ``run_dir/<override dirname>``, as a Hydra multirun names it (leaving out the
    overrides whose key is one of ``exclude_keys``, Hydra's ``hydra.job.config.override_dirname.exclude_keys``:
    an exact key, so ``logger=csv`` is left out and ``logger.backend=csv`` is not).
    """
    seeds = _plain(cfg.seeds)
    given = [o for o in task_overrides if _override_key(o) == "seed"]
    if given:
        raise ConfigError(f"{given[0]} is not allowed with seeds={seeds}: seeds names every run's seed; drop seed=.")
    lists = {k: _plain(cfg.get(k)) for k in per_run if isinstance(_plain(cfg.get(k)), list)}
    drop = {"seeds", *lists}
    base = [o for o in task_overrides if _override_key(o) not in drop]
    out = []
    for i, seed in enumerate(seeds):
        run_cfg = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
        run_cfg.seeds = None
        run_cfg.seed = int(seed)
        per = [f"seed={seed}"]
        for key, values in lists.items():
            run_cfg[key] = values[i]
            per.append(f"{key}={_format(values[i])}")
        overrides = base + per
        shown = sorted(o for o in overrides if _override_key(o) not in exclude_keys)
        name = run_name("__".join(o.replace("=", "-", 1) for o in shown))
        out.append((run_cfg, Path(run_dir) / name, overrides))
    return out


def write_run_files(run_cfg, run_dir: Path, overrides: Sequence[str]) -> Path:
    """``.hydra/config.yaml`` and ``overrides.yaml`` of one run (as Hydra writes them); returns the ``.hydra`` dir."""
    hydra_dir = Path(run_dir) / ".hydra"
    hydra_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(hydra_dir / "config.yaml", OmegaConf.to_yaml(run_cfg))
    atomic_write_text(hydra_dir / "overrides.yaml", OmegaConf.to_yaml(OmegaConf.create(list(overrides))))
    return hydra_dir


def _frames(path: Path) -> int | None:
    if not path.exists():
        return None
    return int(read_checkpoint(path, mmap=True)["header"]["frames"])


def common_resume_frames(run_dirs: Sequence[Path]) -> int:
    """The frame count every run can continue from (its ``checkpoint.pt`` or its ``checkpoint.prev.pt``).

    Puts the previous checkpoint back where a run is one checkpoint ahead of another (a kill between
    two runs' writes); raises :class:`CheckpointError` when there is no common frame count.
    """
    options = []
    for d in run_dirs:
        frames = {f: p for p in (d / CHECKPOINT_NAME, d / PREVIOUS_NAME) if (f := _frames(p)) is not None}
        if not frames:
            raise CheckpointError(f"resume=true but {d} has no checkpoint; run once without resume first.")
        options.append(frames)
    common = set.intersection(*(set(o) for o in options))
    if not common:
        listed = "; ".join(f"{d.name}: {sorted(o)}" for d, o in zip(run_dirs, options))
        raise CheckpointError(f"resume=true but the runs' checkpoints have no frame count in common ({listed}).")
    target = max(common)
    for d, o in zip(run_dirs, options):
        if o[target].name != CHECKPOINT_NAME:  # this run got one checkpoint further: continue from the previous
            os.replace(o[target], d / CHECKPOINT_NAME)
    return target


class VectorizedOffPolicyTrainer:
    """Train ``S`` runs (``trainers``, one per run) with one batched update per gradient step.

    Args:
        trainers: per-run :class:`OffPolicyTrainer` s whose ``loss`` es are ``group.losses`` (in order)
            and whose ``optimizer`` s are built from them; their schedules must be equal.
        group: the :class:`~torchrl_safe.objectives.VectorizedWCSAC` over their losses.
        make_batched_env: ``make_batched_env(seed)`` builds one env of batch ``[S * B]`` (run ``s`` on rows
            ``s*B ..``), collected with :class:`~torchrl_safe.objectives.vectorized.GroupSampler`; every run's
            checkpoint then holds the shared env's state. ``None``: each run collects in its own env.
        generators: one ``torch.Generator`` per run (:func:`capture_stream`), for per-run random streams (see
            the module docstring; needs ``make_batched_env`` and an env with ``seed_blocks``). ``None``: the
            process's generator.
        run_policies: collect the batched env with each run's own collection policy (its ``trainer.policy``,
            through :class:`RunSplitPolicy`) instead of the group's stacked actors: for policies with per-run
            state (SaGui's switch). Needs ``make_batched_env`` and a schedule without random first frames
            when ``generators`` are given.
    """

    def __init__(self, trainers: Sequence[OffPolicyTrainer], group, make_batched_env=None, generators=None,
                 run_policies: bool = False):
        self.trainers = list(trainers)
        self.group = group
        if [t.loss for t in self.trainers] != list(group.losses):
            raise ValueError("VectorizedOffPolicyTrainer: the trainers' losses must be the group's, in order.")
        if len({repr(t.schedule) for t in self.trainers}) != 1:
            raise ValueError("VectorizedOffPolicyTrainer: the runs' schedules differ.")
        self.schedule = self.trainers[0].schedule
        self._fast = None  # decided at the first sample: an empty LazyTensorStorage has no storage tensors yet
        self._bonus = None  # the replays' BatchKNNReward, applied by the direct read (_batch_bonus)
        self.make_batched_env = make_batched_env
        self.run_policies = bool(run_policies)
        if self.run_policies and make_batched_env is None:
            raise ValueError("VectorizedOffPolicyTrainer: run_policies needs make_batched_env (without it each run "
                             "collects with its own policy anyway).")
        if self.run_policies and generators is not None and self.schedule.init_random_frames:
            raise ValueError("VectorizedOffPolicyTrainer: run_policies with per-run generators needs "
                             f"init_random_frames=0 (got {self.schedule.init_random_frames}): the runs' policies "
                             "draw every action.")
        self.generators = None if generators is None else list(generators)
        if self.generators is not None:
            if len(self.generators) != len(self.trainers):
                raise ValueError(f"VectorizedOffPolicyTrainer: {len(self.generators)} generators for "
                                 f"{len(self.trainers)} runs.")
            if make_batched_env is None:
                raise ValueError("VectorizedOffPolicyTrainer: per-run generators need make_batched_env (the runs "
                                 "collect in one env whose blocks of rows have their own streams).")
            group.generators = self.generators
            for t, g in zip(self.trainers, self.generators):
                t.replay.set_rng(g)
                if t.evaluate is not None:
                    t.evaluate = _in_stream(g, t.evaluate)
                t.load_checkpoint = self._loading_into(t, g)
        for i, t in enumerate(self.trainers):
            t.save_checkpoint = self._keeping_previous(t)
            if self.generators is not None:  # the checkpoint's RNG state is the run's own
                t.save_checkpoint = _in_stream(self.generators[i], t.save_checkpoint)

    @staticmethod
    def _loading_into(trainer: OffPolicyTrainer, generator: torch.Generator):
        """``trainer.load_checkpoint`` whose saved RNG state goes to ``generator``, which the replay keeps drawing from
        (torchrl's ``load_state_dict`` would give the replay a generator of its own, a second copy of the stream)."""
        load = _in_stream(generator, trainer.load_checkpoint)

        def load_into_stream():
            frames = load()
            trainer.replay.set_rng(generator)
            return frames

        return load_into_stream

    def _keeping_previous(self, trainer: OffPolicyTrainer):
        save = trainer.save_checkpoint

        def save_keeping_previous():
            path = Path(trainer.checkpointer.path)
            if path.exists():
                os.replace(path, path.with_name(PREVIOUS_NAME))
            return save()

        return save_keeping_previous

    @property
    def optimizers(self):
        return [t.optimizer for t in self.trainers]

    def train(self, resume: bool = False) -> "VectorizedOffPolicyTrainer":
        trainers = self.trainers
        if resume:
            common_resume_frames([Path(t.run_dir) for t in trainers])
            for t in trainers:
                t.load_checkpoint()
                t.good_checkpoint = t.checkpointer.path
            rng = trainers[-1]._resume_state["rng"]
            streams = None if self.generators is None else [g.get_state() for g in self.generators]
            self.group.load_runs(self.optimizers)
        else:  # a fresh start: a previous checkpoint left by an earlier launch here is not this run's
            for t in trainers:
                (Path(t.run_dir) / PREVIOUS_NAME).unlink(missing_ok=True)
        collectors = []
        try:
            if self.make_batched_env is not None:
                collectors = self._start_batched()
            else:
                for t in trainers:
                    collectors.append(t.start_collector())
            if resume:  # each restored collector set its run's saved RNG state: the same one, saved at one boundary
                set_rng_state(rng)
                for g, state in zip(self.generators or [], streams or []):  # building the collector drew from them
                    g.set_state(state)
            if all(c is None for c in collectors):
                return self
            if any(c is None for c in collectors):
                raise CheckpointError("resume=true but some runs have finished and others not; their "
                                      "checkpoints are at different frame counts.")
            for batches in zip(*collectors):
                if len(batches) == 1 and len(trainers) > 1:  # one batched env [S * B, T]: run s's rows
                    batches = batches[0].reshape(len(trainers), -1, *batches[0].shape[1:]).unbind(0)
                for t, batch in zip(trainers, batches):
                    t.collect(batch)
                windows = self._update() if all(t.update_due() for t in trainers) else [None] * len(trainers)
                if any(t.checkpoint_due() for t in trainers) or self._eval_due():
                    self.group.write_back(self.optimizers)
                for t, window in zip(trainers, windows):
                    t.after_update(window)
            self.group.write_back(self.optimizers)
            for t in trainers:
                t.save_checkpoint()
        finally:
            shut = set()
            for t in trainers:
                if t._collector is not None and id(t._collector) in shut:  # the shared collector: shut down once
                    t._collector = None
                elif t._collector is not None:
                    shut.add(id(t._collector))
                t.close()
        return self

    def _start_batched(self) -> list:
        """One collector over one batched env for all runs (built by run 0, shared by every trainer)."""
        from torchrl_safe.objectives.vectorized import GroupSampler

        first, *rest = self.trainers
        per_run = self.generators is not None
        init = self.schedule.init_random_frames
        collecting = [False]  # the collector calls its policy once when built: that is an actor draw, not a random frame
        if self.run_policies:
            sampler = RunSplitPolicy([t.policy for t in self.trainers], self.generators)
        else:
            sampler = GroupSampler(self.group, random_phase=(lambda: collecting[0] and first.frames < init)
                                   if per_run else None)

        def make_env(seed):
            env = self.make_batched_env(seed)
            if per_run:
                seed_blocks(env, [t.seed for t in self.trainers])  # run s's rows: the stream of its seed
                if not self.run_policies:
                    sampler.set_action_spec(env.action_spec)
            return env

        collector = first.start_collector(make_env, sampler, runs=len(self.trainers), random_frames=not per_run)
        collecting[0] = True
        if collector is None:
            return [None] * len(self.trainers)
        for t in rest:
            t._env, t._collector, t._resume_state = first._env, collector, None
            t.begin()
        return [collector]

    def _eval_due(self) -> bool:
        t = self.trainers[0]
        s = self.schedule
        return bool(s.eval_every) and t.evaluate is not None and t.frames // s.eval_every > t._last_eval

    def _fast_replays(self) -> bool:
        from torchrl.data import TensorDictReplayBuffer
        from torchrl.data.replay_buffers.samplers import RandomSampler

        bonuses = [self._batch_bonus(t.replay) for t in self.trainers]
        self._bonus = bonuses[0] if bonuses[0] is not False else None
        if any(b is False for b in bonuses) or len({self._bonus_settings(b) for b in bonuses}) > 1:
            return False
        if self._bonus is not None and self._bonus.reward_key not in self.group.in_keys:
            return False
        return all(type(t.replay) is TensorDictReplayBuffer and type(t.replay._sampler) is RandomSampler
                   and is_tensor_collection(getattr(t.replay._storage, "_storage", None)) for t in self.trainers)

    @staticmethod
    def _batch_bonus(replay):
        """A replay's transform as the direct read sees it: None (no transform), its lone
        :class:`~torchrl_safe.transforms.BatchKNNReward` adding to the reward (which the direct read applies to the
        ``[S, B]`` stack, each run's ``B`` rows among themselves, as each replay's ``sample()`` does), else False."""
        from torchrl_safe.transforms import BatchKNNReward

        transform = getattr(replay, "_transform", None)
        if transform is None or len(transform) == 0:
            return None
        if len(transform) == 1 and type(transform[0]) is BatchKNNReward and transform[0].add_to_reward:
            return transform[0]
        return False

    @staticmethod
    def _bonus_settings(bonus) -> tuple | None:
        return None if bonus is None else (bonus.in_keys[0], bonus.k, repr(bonus.features), bonus.scale,
                                           bonus.reward_key)

    def sample(self):
        """One batch from each run's replay, stacked to ``[S, B]`` (a TensorDict, or the tuple of ``group.in_keys``).

        Replays with a ``sample_columns(keys)`` method (SaGui's ``MixtureReplay``) are read through it. Uniform
        buffers are read directly: the same index draw as ``replay.sample()`` (``RandomSampler``,
        same random numbers), then only the entries the loss reads, gathered per run from the storage tensors
        and stacked, as the tuple :meth:`VectorizedWCSAC.forward` also takes (the generic ``sample()`` +
        ``torch.stack`` costs about as much as the batched update at Spy size). A replay transform stops the direct
        read, except a lone :class:`~torchrl_safe.transforms.BatchKNNReward` (SAC-Lag-IR's batch bonus), which it
        applies to the stack itself (0.58 ms per 3 x 32 batch here, against 2.8 ms through ``sample()``).
        """
        trainers = self.trainers
        if self._fast is None:
            self._fast = self._fast_replays()
            self._columns_of_replays = all(callable(getattr(t.replay, "sample_columns", None)) for t in trainers)
        if not self._fast and self._columns_of_replays:  # e.g. SaGui's MixtureReplay: its own direct read
            columns = [t.replay.sample_columns(self.group.in_keys) for t in trainers]
            return tuple(torch.stack(cols) for cols in zip(*columns))
        if not self._fast:  # each run's sample (from its own stream: set_rng), only the entries the group reads
            return torch.stack([t.replay.sample().select(*self.group.in_keys) for t in trainers])
        idx = [t.replay._storage._rand_given_ndim(t.replay._batch_size) for t in trainers]
        columns = self._columns()
        batch = [torch.stack([col[i] for col, i in zip(cols, idx)]) for cols in columns]
        if self._bonus is not None:  # the replays' BatchKNNReward, on the stack (see _batch_bonus)
            bonus = self._bonus
            states = torch.stack([t.replay._storage._storage.get(bonus.in_keys[0])[i] for t, i in zip(trainers, idx)])
            slot = self.group.in_keys.index(bonus.reward_key)
            reward = batch[slot]
            batch[slot] = reward + bonus.scale * bonus.intrinsic_reward(states).to(reward.dtype).reshape(reward.shape)
        return tuple(batch)

    def _columns(self) -> list[list[torch.Tensor]]:
        """Per entry the group reads, each run's storage tensor (looked up again when a storage was reallocated)."""
        stores = [t.replay._storage._storage for t in self.trainers]
        cached = getattr(self, "_cached_columns", None)
        if cached is not None and all(a is b for a, b in zip(cached[0], stores)) and \
                all(st.get(self.group.in_keys[0]) is c for st, c in zip(stores, cached[1][0])):
            return cached[1]
        columns = [[st.get(key) for st in stores] for key in self.group.in_keys]
        self._cached_columns = (stores, columns)
        return columns

    def _update(self) -> list[dict]:
        group, trainers = self.group, self.trainers
        totals: dict[str, torch.Tensor] = {}
        n = self.schedule.updates_per_batch
        for _ in range(n):
            batch = self.sample()
            out = group.update(batch)
            total = sum(out[k] for k in out if k.startswith("loss"))  # [S]
            if not bool(torch.isfinite(total).all()):
                s = int((~torch.isfinite(total)).nonzero()[0])
                t = trainers[s]
                t.guard.check_loss(total[s], {k: v[s] for k, v in out.items()}, t.frames, t.updates + 1)
            for k, v in out.items():
                totals[k] = totals[k] + v if k in totals else v
        group.write_actors()
        for t in trainers:
            t.updates += n
        means = {k: (v / max(1, n)).tolist() for k, v in totals.items()}
        return [{k: v[s] for k, v in means.items()} for s in range(len(trainers))]
