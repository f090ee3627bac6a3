"""SaGui (chapter 5): a safe guide trained without the task's reward, then a student guided by it.

    python recipes/sagui.py stage=all env=sagui_static                       # guide, then student
    python recipes/sagui.py stage=guide env=sagui_static                     # Algorithm 3 only
    python recipes/sagui.py stage=guide guide_training.auxiliary_reward=none # MAXENT guide
    python recipes/sagui.py stage=student guide=<run dir or policy.pt> sampling=linear_decay reg=fixreg
    python recipes/sagui.py stage=student guide=... sampling=student_only reg=none   # SAC-Lag from scratch
    python recipes/sagui.py stage=student guide=... critic=gaussian alpha=0.5         # risk-averse SaGui
    python recipes/sagui.py stage=student guide=... sampling=lookahead_switch          # not Algorithm 6: see below
    python recipes/sagui.py stage=all seeds=[0,1,2]                          # 3 runs, one process (issue 16)
    python recipes/sagui.py stage=student seeds=[0,1] guide=[<run0>,<run1>]  # one guide per run (or one for all)

Guide (Algorithm 3): SAC-Lag with a fixed entropy weight on the goal-free guide env
(``<env>_guide``) with the displacement reward of eq 5.5 replacing the (zero) env reward.
Its ``policy.pt`` records the ordered observation parts it reads. After every guide epoch
(``guide_training.epoch_frames``) the guide is checked alone *in the student env* through the safety
mapping (``guide_training.eval_episodes`` stochastic episodes from the student's starts, with its
horizon); the safest epoch within the guide's limit (``guide_training.cost_limit``, null = the guide
env's d) is kept as ``policy.pt`` with its cost critic and d̄, and a guide that never meets the limit
is refused with its measured cost (no ``policy.pt``; the last epoch is ``last_policy.pt``).

Student (Algorithm 4): the guide/student switch policy collects (``sampling=``), the
safety mapping feeds the guide the student's observation parts it knows, and the
distillation loss (``reg=``, default eq 5.6's w = omega) trains the student with the importance ratios
of eq 5.8. The guide is first checked in the student env as above and refused if it fails
(``guide_check``). ``sampling=lookahead_switch`` departs from Algorithm 6: the guide's cost critic
judges each student action before it is executed (``torchrl_safe/collectors/switch_policy.py``).
Each epoch (``epoch_frames``) tests the target policy pi° and the behaviour policy pi_b
(``test_episodes`` each) and records the training episodes of pi_b.

With ``seeds=[...]`` each stage of the S runs trains in one process (:func:`train_group`): one batched env, each
run's own switch policy on its rows, one batched update per step (``VectorizedWCSAC`` for the guides,
``VectorizedDistillation`` for the students); each run writes what a single run writes into its own
``<run dir>/<overrides>/`` (a multirun's layout) and is the run its seed gives alone (``tests/test_sagui_vectorized.py``).

Outputs (Hydra run dir): ``guide/`` (policy.pt, last_policy.pt, kept/, selection.json with every check,
progress.csv, checkpoint.pt) and ``student/`` (policy.pt, progress.csv, checkpoint.pt, ``curves.json``
with one row per epoch: pi_b's and pi°'s costs and returns, the KL weight, omega, the guide's share
of the epoch's steps and the update count,
``curves.png`` as in figures 5.6-5.8, eval.json, cost_distribution.png).
"""

from __future__ import annotations

import json
import math
import shutil
import sys
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from torchrl.envs.utils import ExplorationType

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from torchrl_safe.collectors import (  # noqa: E402
    EpisodeTap,
    GuideStudentPolicy,
    MixtureReplay,
    add_switch_state,
)
from torchrl_safe.conventions import discounted_cost_limit  # noqa: E402
from torchrl_safe.envs.state import EnvCheckpoint  # noqa: E402
from torchrl_safe.evaluation import format_metrics_table, plot_training_curves, run_episodes  # noqa: E402
from torchrl_safe.io import FileFormatError, atomic_write_text, read_json  # noqa: E402
from torchrl_safe.modules import (  # noqa: E402
    build_state_action_critic,
    collection_policy,
    load_critic,
    load_policy,
    save_policy,
)
from torchrl_safe.objectives import DistillationLoss  # noqa: E402
from torchrl_safe.objectives.builders import make_cost_critic  # noqa: E402
from torchrl_safe.training.guard import exits_on_nonfinite  # noqa: E402
from torchrl_safe.training.guide_check import (  # noqa: E402
    CERTIFY_SEED,
    CHECK_SEED,
    GuideRefused,
    GuideSelection,
    check_guide,
    guide_check_env,
)
from torchrl_safe.training.run_settings import check_run_settings, restore_hydra_files  # noqa: E402
from torchrl_safe.training.schema import validate_known_keys  # noqa: E402
from torchrl_safe.training.vectorized import run_configs, validate_seeds, write_run_files  # noqa: E402
from torchrl_safe.training import (  # noqa: E402
    ConfigError,
    OffPolicyTrainer,
    RunLogger,
    Schedule,
    build_actor,
    build_env,
    build_loss,
    build_optimizer,
    build_replay,
    build_target_updater,
    checkpoint_frames,
    configure_cpu,
    evaluate_policy,
)
from torchrl_safe.training import hydra_support  # noqa: E402,F401  (registers ${run_name:...})
from torchrl_safe.training.sagui_config import (  # noqa: E402
    EXPLORATION,
    guide_env_name,
    guide_file,
    validate_sagui_config,
)
from torchrl_safe.transforms import DisplacementReward, InterventionCost, SafetyMapping, observation_parts  # noqa: E402

PER_RUN = ("alpha", "cost_limit", "guide")  # settings that may be a list, one entry per run of seeds=[...]



# -- the guide's safety check in the student env (torchrl_safe.training.guide_check) -------------------
def guide_limit(cfg, spec_or_env_limit) -> float:
    """The guide's episode cost limit: ``guide_training.cost_limit``, else the guide's own (Assumption 5.2)."""
    g = cfg.guide_training.cost_limit
    return float(g if g is not None else spec_or_env_limit)


def cost_critic_entry(loss, net_cfg, obs_dim: int, act_dim: int, **info) -> dict:
    """The guide's cost critic Q^c(s, a) as a policy-file critic entry (plain state dict + its shape)."""
    params = loss.cost_critic.cost_network_params.detach().flatten_keys(".")
    state = {k: v.clone() for k, v in params.items()}
    out = int(state[max(k for k in state if k.endswith("bias"))].numel())
    net = {"observation_dim": obs_dim, "action_dim": act_dim, "hidden_sizes": list(net_cfg.hidden_sizes),
           "activation": net_cfg.get("activation", "relu"), "out_features": out, "out_key": "cost_value"}
    return {"kind": "state_action", "net": net, "state_dict": state, "info": info}


# -- guide (Algorithm 3) -------------------------------------------------------------------------
def train_guide(cfg, run_dir: Path) -> Path:
    """Algorithm 3 for one run: build, train, keep the safest checked epoch (:func:`finish_guide`)."""
    run = build_guide(cfg, run_dir)
    run["trainer"].train(resume=cfg.resume and (run_dir / "checkpoint.pt").exists())
    return finish_guide(run)


def build_guide(cfg, run_dir: Path, progress: bool = True) -> dict:
    """The guide run's env maker, loss and trainer (whose per-epoch check keeps the safest guide)."""
    g = cfg.guide_training
    name = guide_env_name(cfg)

    def first():
        if g.auxiliary_reward == "none":
            return ()
        return (DisplacementReward(position_key=g.position_key, scale=g.displacement_scale, mode="replace"),)

    num_envs = cfg.env.num_envs
    env = build_env(cfg.env, cfg.seed, num_envs, name=name, reward_transforms=first())
    d = float(g.cost_limit if g.cost_limit is not None else env.base_env.cost_limit)
    guide_cfg = OmegaConf.merge(
        cfg,
        {
            "alpha": 1.0,
            "cost_limit": d,
            "algo": {"fixed_entropy_weight": bool(g.fixed_entropy_weight), "init_entropy_weight": float(g.entropy_weight)},
        },
    )
    # The guide is SAC-Lag whatever the student's critic: replace the critic node (a merge would keep the
    # student's Gaussian/IQN settings). Published guide: safety-weight lr x50, damping 10.
    guide_cfg.critic = OmegaConf.create({"name": "expected", "safety_lr_multiplier": 50.0, "damping_scale": 10.0})
    actor, actor_net = build_actor(env, cfg.network)
    loss, d_bar = build_loss(guide_cfg, env, actor)
    print(f"guide: SAC-Lag on {name} (reward: {g.auxiliary_reward}), d={d:g}, d̄={d_bar:.4f}; {run_dir}")
    eval_env = build_env(cfg.env, cfg.seed + 1_000_003, cfg.env.get("eval_num_envs", 10), name=name,
                         reward_transforms=first())
    # Every guide epoch: the guide is checked in the student env (same starts and horizon as the student,
    # through the safety mapping); the safest epoch that meets the guide's limit is kept as policy.pt.
    keys = observation_parts(env)
    checker = guide_check_env(cfg.env, cfg.seed + CHECK_SEED, keys)
    limit = guide_limit(cfg, d)
    obs_dim, act_dim = actor_net["observation_dim"], actor_net["action_dim"]
    critic_info = {"d_bar": float(d_bar), "cost_limit": d, "gamma": float(cfg.algo.gamma),
                   "horizon": int(env.base_env.max_episode_steps), "env": name}
    resume_frames = checkpoint_frames(run_dir) if cfg.resume else None
    selection = GuideSelection(run_dir / "selection.json", student_env=cfg.env.name, limit=limit,
                               episodes=int(g.eval_episodes), resume_frames=resume_frames)

    def save(path, frames, cost):
        return save_policy(path, actor, "tanh_normal", actor_net, observation_keys=keys, env=name, cost_limit=d,
                           auxiliary_reward=g.auxiliary_reward, frames=frames, student_env=cfg.env.name,
                           student_env_cost=cost, critics={"cost": cost_critic_entry(loss, cfg.network, obs_dim,
                                                                                     act_dim, **critic_info)})

    def check_epoch(_episodes: int) -> dict:
        cost, ret = check_guide(checker, actor, int(g.eval_episodes), cfg.seed + CHECK_SEED)
        keep = selection.add(trainer.frames, cost, ret)["kept"]
        if keep:  # each new safest guide is kept (small files): a resume can still pick an earlier one
            save(run_dir / "kept" / f"frames_{trainer.frames}.pt", trainer.frames, cost)
        selection.save()
        print(f"guide check in {cfg.env.name}: frames={trainer.frames} cost={cost:.2f} return={ret:.3f} "
              f"(limit {limit:g}){' kept' if keep else ''}", flush=True)
        return {"student_env_cost": cost, "student_env_return": ret}

    def make_env(seed, worlds=num_envs):
        return build_env(cfg.env, seed, worlds, name=name, reward_transforms=first())

    trainer = OffPolicyTrainer(
        make_env=make_env,
        evaluate=check_epoch,
        eval_episodes=int(g.eval_episodes),
        policy=collection_policy(actor),
        loss=loss,
        optimizer=build_optimizer(loss, cfg.algo.lr),
        target_updater=build_target_updater(loss, cfg.algo.tau),
        replay=build_replay(cfg.schedule.buffer_size, cfg.schedule.batch_size),
        schedule=Schedule.from_config(g.total_frames, {**OmegaConf.to_container(cfg.schedule),
                                                       "eval_every": int(g.epoch_frames)}),
        run_dir=str(run_dir),
        seed=cfg.seed,
        logger=RunLogger(run_dir, backend=cfg.logger.backend, experiment="sagui_guide", project=cfg.logger.project,
                         resume_frames=resume_frames),
        progress=progress,
    )
    if not cfg.resume:  # a fresh start: an earlier run's kept guides are not this run's
        for old in [run_dir / "policy.pt", *sorted((run_dir / "kept").glob("frames_*.pt"))]:
            old.unlink(missing_ok=True)
    return {"cfg": cfg, "run_dir": run_dir, "trainer": trainer, "loss": loss, "actor": actor, "make_env": make_env,
            "eval_env": eval_env, "save": save, "selection": selection, "limit": limit, "d": d, "name": name,
            "checker": checker}


def finish_guide(run: dict) -> Path:
    """``last_policy.pt``, then the kept epoch that passes its certification (``guide_training.certify_episodes``
    more episodes on other starts, :meth:`GuideSelection.trusted`) as ``policy.pt``; :class:`GuideRefused` when
    no epoch met the limit or none passes."""
    cfg, run_dir, trainer, selection = (run[k] for k in ("cfg", "run_dir", "trainer", "selection"))
    actor, eval_env, limit, d, name = (run[k] for k in ("actor", "eval_env", "limit", "d", "name"))
    g = cfg.guide_training
    run["save"](run_dir / "last_policy.pt", trainer.frames, selection.rows[-1]["cost"] if selection.rows else None)
    eps = run_episodes(eval_env, actor, g.eval_episodes, exploration=ExplorationType.RANDOM)
    print(f"guide (last epoch): {g.eval_episodes} stochastic episodes on {name}: return {eps.returns.mean():.3f}, "
          f"cost {eps.costs.mean():.2f} (d={d:g})")
    n = int(g.get("certify_episodes", 0) or 0)

    def certify(frames: int) -> tuple[float, float]:
        guide, _ = load_policy(run_dir / "kept" / f"frames_{frames}.pt")
        return check_guide(run["checker"], guide, n, cfg.seed + CERTIFY_SEED)

    chosen = selection.trusted(n, certify, hint=(
        f"No policy.pt was written (the last epoch's guide is {run_dir / 'last_policy.pt'}); train it longer "
        "(guide_training.total_frames) or set guide_training.cost_limit (guide_training.certify_episodes=0 trusts "
        "the per-epoch checks alone)."))
    shutil.copyfile(run_dir / "kept" / f"frames_{chosen['frames']}.pt", run_dir / "policy.pt")
    print(f"guide: kept the epoch at frames={chosen['frames']}, cost {chosen['cost']:.2f} <= {limit:g} in "
          f"{cfg.env.name}; saved {run_dir / 'policy.pt'}")
    return run_dir / "policy.pt"


# -- student (Algorithm 4) -----------------------------------------------------------------------
def lookahead_threshold(cfg, d_bar) -> tuple[float | None, str]:
    """The look-ahead switch's threshold on Q^c_guide(Xi(s), a_student) and where it came from: ``sampling.threshold``
    when set, else ``sampling.threshold_fraction`` x the guide's d̄ (None when the guide records no d̄)."""
    if cfg.sampling.threshold is not None:
        return float(cfg.sampling.threshold), ""
    if d_bar is None:
        return None, ""
    fraction = float(cfg.sampling.threshold_fraction)
    return fraction * float(d_bar), f" ({fraction:g} x the guide's d̄ = {float(d_bar):.4f})"


def lookahead_options(cfg, guide_path: Path) -> dict:
    """The look-ahead switch's keyword arguments of :class:`GuideStudentPolicy`: the guide's cost critic from its
    policy file, the threshold (:func:`lookahead_threshold`) and how control returns; refused without either."""
    loaded = load_critic(guide_path, "cost")
    if loaded is None:
        raise SystemExit(f"Refused: sampling=lookahead_switch needs the guide's cost critic, and "
                         f"guide={guide_path} carries none (train the guide with stage=guide).")
    guide_critic, info = loaded
    threshold, source = lookahead_threshold(cfg, info.get("d_bar"))
    if threshold is None:
        raise SystemExit(f"Refused: guide={guide_path} records no d̄ for its cost critic; set sampling.threshold.")
    s = cfg.sampling
    print(f"look-ahead switch: the guide acts when Q^c_guide(Xi(s), a_student) > {threshold:.4f}{source}; control "
          f"returns {s.return_control}" + (f" (k={s.safe_steps})" if s.return_control == "after_k" else "")
          + (f"; each intervention costs the learner {float(s.intervention_cost):g}"
             if float(s.intervention_cost) > 0 else "")
          + (f"; blocked proposals teach the cost critic (weight {float(s.proposal_cost_weight):g})"
             if float(s.proposal_cost_weight) > 0 else ""))
    return {"guide_cost_critic": guide_critic, "threshold": threshold, "return_control": s.return_control,
            "safe_steps": int(s.safe_steps)}


def check_student_guide(cfg, guide, spec: dict, path: Path) -> None:
    """Check the guide alone in the student env through Xi (the check the guide stage keeps its epochs by);
    :class:`GuideRefused` when its mean episode cost is above the guide's limit."""
    limit = guide_limit(cfg, spec["metadata"].get("cost_limit", cfg.cost_limit if cfg.cost_limit is not None
                                                  else cfg.env.cost_limit))
    episodes, seed = int(cfg.guide_training.eval_episodes), cfg.seed + CHECK_SEED
    env = guide_check_env(cfg.env, seed, spec["observation_keys"] or ["observation"])
    cost, ret = check_guide(env, guide, episodes, seed)
    print(f"guide check in {cfg.env.name}: mean episode cost {cost:.2f}, return {ret:.3f} over {episodes} episodes "
          f"(limit {limit:g})")
    if not cost <= limit:
        raise GuideRefused(
            f"guide={path} fails its safety check in the student env {cfg.env.name}: a mean episode cost of "
            f"{cost:.2f} over {episodes} episodes through the safety mapping, above the guide's limit {limit:g} "
            "(guide_training.cost_limit, null = the guide's own d). Train a safer guide (stage=guide keeps only "
            "epochs that pass), or set guide_check=false to use it anyway.")


def train_student(cfg, guide_path: Path, run_dir: Path) -> dict:
    """Algorithm 4 for one run: build (checking the guide first), train, evaluate pi° (:func:`finish_student`)."""
    run = build_student(cfg, guide_path, run_dir)
    run["trainer"].train(resume=cfg.resume and (run_dir / "checkpoint.pt").exists())
    return finish_student(run)


def build_student(cfg, guide_path: Path, run_dir: Path, progress: bool = True) -> dict:
    """The student run (its guide checked in the student env, refused with :class:`GuideRefused` if it fails)."""
    try:
        guide, spec = load_policy(guide_file(guide_path))
    except FileFormatError as err:
        raise SystemExit(f"Refused: guide={guide_path}: {err}") from None
    guide.requires_grad_(False)
    guide_keys = spec["observation_keys"] or ["observation"]
    name, num_envs = cfg.env.name, cfg.env.num_envs
    eval_worlds = cfg.env.get("eval_num_envs", 10)

    def student_env(seed, worlds, switch: bool):
        env = build_env(cfg.env, seed, worlds, name=name)
        env.append_transform(SafetyMapping.for_env(env.base_env, guide_keys))
        return add_switch_state(env) if switch else env

    env = student_env(cfg.seed, num_envs, True)
    if env.observation_spec["guide_observation"].shape[-1] != spec["net"]["observation_dim"]:
        raise SystemExit(
            f"The guide reads {spec['net']['observation_dim']} inputs but the mapped parts {guide_keys} of {name} "
            f"give {env.observation_spec['guide_observation'].shape[-1]}: a guide of another env?"
        )
    mode = cfg.sampling.mode
    linear = mode == "linear_decay"
    # the look-ahead switch's settings, the guide's cost critic among them (read before any work)
    lookahead = lookahead_options(cfg, guide_file(guide_path)) if mode == "lookahead_switch" else {}
    if cfg.guide_check:  # the guide must be safe where the student trains, or no student trains
        check_student_guide(cfg, guide, spec, guide_file(guide_path))
    d = float(cfg.cost_limit if cfg.cost_limit is not None else cfg.env.cost_limit)
    horizon = int(env.base_env.max_episode_steps)
    d_bar = discounted_cost_limit(d, cfg.algo.gamma, horizon, mode=cfg.env.get("cost_limit_mode", "initial"))
    actor, actor_net = build_actor(env, cfg.network)
    obs_dim, act_dim = actor_net["observation_dim"], actor_net["action_dim"]
    hidden, activation = list(cfg.network.hidden_sizes), cfg.network.get("activation", "relu")
    critic_cfg = OmegaConf.to_container(cfg.critic, resolve=True)
    cost_critic = make_cost_critic(critic_cfg["name"], obs_dim, act_dim, hidden, gamma=cfg.algo.gamma,
                                   activation=activation, **{k: v for k, v in critic_cfg.items() if k != "name"})
    epochs = max(1, cfg.total_frames // cfg.epoch_frames)
    updates_total = max(1, (cfg.total_frames // cfg.schedule.frames_per_batch) * cfg.schedule.updates_per_batch)
    loss = DistillationLoss(
        actor,
        build_state_action_critic(obs_dim, act_dim, hidden, activation),
        cost_critic,
        cost_limit=d_bar,
        regularization=cfg.reg.name,
        kl_weight=float(cfg.reg.kl_weight or 0.0),
        decay_updates=updates_total if cfg.reg.name == "decreg" else None,
        ratio_in_square=bool(cfg.sampling.get("ratio_in_square", False)),
        alpha=float(cfg.alpha),
        gamma=cfg.algo.gamma,
        num_qvalue_nets=cfg.algo.num_qvalue_nets,
        init_entropy_weight=cfg.algo.init_entropy_weight,
        fixed_entropy_weight=cfg.algo.fixed_entropy_weight,
        target_entropy=cfg.algo.get("target_entropy", "auto"),
        init_safety_weight=cfg.algo.init_safety_weight,
        damping_scale=critic_cfg.get("damping_scale", 0.0),
        safety_lr_multiplier=critic_cfg.get("safety_lr_multiplier", 1.0),
        safety_actions=cfg.algo.get("safety_actions", "buffer"),  # "policy": eq 3.14 at pi°'s own actions
        # the look-ahead switch: the guide's judgement of the proposals it blocked lifts the student's cost critic
        proposal_cost_weight=float(cfg.sampling.proposal_cost_weight) if mode == "lookahead_switch" else 0.0,
        action_dim=act_dim,
    )

    def switch_policy(**kwargs):
        return GuideStudentPolicy(actor, guide, mode=mode, ratio_clip=tuple(cfg.sampling.ratio_clip), **lookahead,
                                  **kwargs)

    policy = switch_policy(decay_rate=1.0 / epochs if linear else 0.0,
                           decay_every=cfg.epoch_frames if linear else None)
    batch = cfg.schedule.batch_size
    if mode in ("control_switch", "lookahead_switch"):
        replay = MixtureReplay(max(batch, cfg.schedule.buffer_size // 2), cfg.sampling.student_fraction,
                               require_both=bool(cfg.sampling.get("require_both") or False), batch_size=batch)
    else:
        replay = build_replay(cfg.schedule.buffer_size, batch)
    kappa = float(cfg.sampling.intervention_cost) if mode == "lookahead_switch" else 0.0
    tap = EpisodeTap(replay, relabel=InterventionCost(kappa) if kappa > 0 else None)

    test_plain = student_env(cfg.seed + 1_000_003, eval_worlds, False)
    test_switch = student_env(cfg.seed + 2_000_003, eval_worlds, True)
    exploration = EXPLORATION[cfg.test_exploration]
    # On resume, keep the epoch rows up to the checkpoint (later ones are recomputed).
    resume_frames = checkpoint_frames(run_dir) if cfg.resume else None
    curves: list[dict] = []
    if resume_frames is not None and (run_dir / "curves.json").exists():
        rows = read_json(run_dir / "curves.json", "the curves.json a SaGui student run writes")["rows"]
        curves = [r for r in rows if r["frames"] <= resume_frames]

    epoch_start = {"frames": curves[-1]["frames"] if curves else 0,
                   "guide_frames": curves[-1].get("guide_frames_total", 0) if curves else 0}

    def test_epoch(_episodes: int) -> dict:
        frames = tap.frames
        train_ret, train_cost, n = tap.since(epoch_start["frames"])
        epoch_steps = max(1, frames - epoch_start["frames"])
        # The epoch's schedule: the KL weight w of eq 5.6 (reg=sagui: w = omega), omega itself, the guide's
        # share of the epoch's collected steps and the gradient steps so far.
        row = {"frames": frames, "behaviour_return": train_ret, "behaviour_cost": train_cost, "train_episodes": n,
               "p_guide": float(policy.p_guide), "kl_weight": float(loss.kl_weight),
               "safety_weight": float(loss.safety_weight.detach().mean()),
               "guide_share": (tap.guide_frames - epoch_start["guide_frames"]) / epoch_steps,
               "guide_frames_total": tap.guide_frames, "updates": trainer.updates}
        epoch_start.update(frames=frames, guide_frames=tap.guide_frames)
        if cfg.test_episodes:
            target = run_episodes(test_plain, actor, cfg.test_episodes, exploration=exploration)
            behaviour_policy = switch_policy(p_guide=float(policy.p_guide), p_stepwise=float(policy.p_stepwise))
            behaviour = run_episodes(test_switch, behaviour_policy, cfg.test_episodes, exploration=ExplorationType.RANDOM)
            row.update(target_return=float(target.returns.mean()), target_cost=float(target.costs.mean()),
                       test_behaviour_return=float(behaviour.returns.mean()),
                       test_behaviour_cost=float(behaviour.costs.mean()))
        curves.append(row)
        atomic_write_text(run_dir / "curves.json", json.dumps({"cost_limit": d, "rows": curves}, indent=1))
        print(" ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()), flush=True)
        return {k: v for k, v in row.items() if k != "frames"}

    schedule = Schedule.from_config(
        cfg.total_frames, {**OmegaConf.to_container(cfg.schedule), "eval_every": cfg.epoch_frames, "init_random_frames": 0}
    )
    print(f"student: {mode} sampling, reg={cfg.reg.name}, critic={cfg.critic.name} alpha={cfg.alpha} on {name}: "
          f"d={d:g}, d̄={d_bar:.4f}, guide {guide_file(guide_path)} reads {guide_keys}; {run_dir}")
    trainer = OffPolicyTrainer(
        make_env=lambda seed: student_env(seed, num_envs, True),
        policy=policy,
        loss=loss,
        optimizer=build_optimizer(loss, cfg.algo.lr),
        target_updater=build_target_updater(loss, cfg.algo.tau),
        replay=tap,
        schedule=schedule,
        run_dir=str(run_dir),
        seed=cfg.seed,
        logger=RunLogger(run_dir, backend=cfg.logger.backend, experiment="sagui_student", project=cfg.logger.project,
                         resume_frames=resume_frames),
        evaluate=test_epoch,
        eval_episodes=cfg.test_episodes,
        extra_state={"policy": policy, "test_plain": EnvCheckpoint(test_plain), "test_switch": EnvCheckpoint(test_switch)},
        postfix={"ω": "safety_weight", "w": "kl_weight"},
        progress=progress,
    )
    return {"cfg": cfg, "run_dir": run_dir, "trainer": trainer, "loss": loss, "actor": actor, "actor_net": actor_net,
            "env": env, "make_env": lambda seed, worlds: student_env(seed, worlds, True), "curves": curves,
            "test_plain": test_plain, "d": d, "env_name": name, "guide_keys": guide_keys}


def finish_student(run: dict) -> dict:
    """``policy.pt``, ``curves.png`` and the risk-aware evaluation of pi° (``eval.json``)."""
    cfg, run_dir, trainer, actor, env = (run[k] for k in ("cfg", "run_dir", "trainer", "actor", "env"))
    actor_net, curves, test_plain, d, name = (run[k] for k in ("actor_net", "curves", "test_plain", "d", "env_name"))
    mode = cfg.sampling.mode
    save_policy(run_dir / "policy.pt", actor, "tanh_normal", actor_net, observation_keys=observation_parts(env),
                env=name, frames=trainer.frames, sampling=mode, reg=cfg.reg.name)
    if curves:
        series = {k: [r.get(k, math.nan) for r in curves] for k in curves[0]}
        plot_training_curves({f"SaGui ({mode}, {cfg.reg.name})": series}, d, run_dir / "curves.png")
    metrics = evaluate_policy(test_plain, actor, cfg.eval_episodes, d, run_dir=run_dir, alpha=cfg.alpha,
                              exploration=cfg.test_exploration, label=f"student ({mode})")
    print(format_metrics_table(metrics))
    return metrics


# -- S runs in one process (seeds=[...], issue 16) ---------------------------------------------------
def train_group(cfg, runs: list) -> list:
    """Each stage of ``S`` runs as one batched update: the guides (``VectorizedWCSAC``), then the students
    (``VectorizedDistillation``), each run in its own directory with its own env rows, random stream, buffers,
    switch state, checks, logs, checkpoints and outputs, as :func:`train_guide` / :func:`train_student` make them.

    A run whose guide is refused (no epoch met its limit) is reported and left out of the student stage; the
    launch then exits with the refusals after the other students have trained.
    """
    from torchrl_safe.objectives import VectorizedDistillation, VectorizedWCSAC
    from torchrl_safe.training.vectorized import VectorizedOffPolicyTrainer, common_resume_frames, run_stream

    streams = {d: torch.Generator().manual_seed(int(c.seed)) for c, d, _ in runs}  # as main seeds a single run
    guides = {d: Path(c.guide) if c.guide else None for c, d, _ in runs}
    refused: dict[Path, str] = {}

    def stage(part: str, build, group_class, finish, members) -> dict:
        dirs = [d / part for _, d, _ in members]
        if cfg.resume and any((p / "checkpoint.pt").exists() for p in dirs):
            common_resume_frames(dirs)
        built = []
        for i, (c, d, _) in enumerate(members):
            with run_stream(streams[d]):
                built.append(build(c, d, i == 0))
        group = group_class([b["loss"] for b in built], lr=cfg.algo.lr, tau=cfg.algo.tau).to(cfg.device)
        worlds = len(members) * int(cfg.env.num_envs)
        VectorizedOffPolicyTrainer(
            [b["trainer"] for b in built], group, make_batched_env=lambda seed: built[0]["make_env"](seed, worlds),
            generators=[streams[d] for _, d, _ in members], run_policies=part == "student",
        ).train(resume=cfg.resume and all((p / "checkpoint.pt").exists() for p in dirs))
        out = {}
        for b, (_, d, _) in zip(built, members):
            with run_stream(streams[d]):  # what a single run does next continues its own stream
                try:
                    out[d] = finish(b)
                except GuideRefused as err:
                    refused[d] = str(err)
                    print(f"Refused ({d.name}): {err}", flush=True)
        return out

    if cfg.stage in ("guide", "all"):
        guides.update(stage("guide", lambda c, d, first: build_guide(c, d / "guide", progress=first),
                            VectorizedWCSAC, finish_guide, runs))
    results = []
    if cfg.stage in ("student", "all"):
        members = [r for r in runs if r[1] not in refused]
        if members:
            keys = []

            def build(c, d, first):  # every run's guide is checked before any student trains
                run = build_student(c, guides[d], d / "student", progress=first)
                if keys and run["guide_keys"] != keys[0]:  # the batched env maps one set of parts for all
                    raise SystemExit(f"Refused: guide={guides[d]} reads {run['guide_keys']}, the first run's guide "
                                     f"{keys[0]}; the runs of a group share one student env.")
                keys.append(run["guide_keys"])
                return run

            metrics = stage("student", build, VectorizedDistillation, finish_student, members)
            results = [metrics[d] for _, d, _ in members]
    if refused:
        raise SystemExit("Refused: " + "; ".join(f"{d.name}: {msg}" for d, msg in refused.items()))
    return results


@hydra.main(config_path="../conf", config_name="sagui", version_base="1.3")
@exits_on_nonfinite
def main(cfg: DictConfig) -> dict | list:
    out = Path(HydraConfig.get().runtime.output_dir)
    parts = {"guide": ["guide"], "student": ["student"], "all": ["guide", "student"]}.get(cfg.stage, [])
    try:
        validate_known_keys(cfg, "sagui")
        seeds = validate_seeds(cfg, per_run=PER_RUN)
        hydra_cfg = HydraConfig.get()
        runs = None if seeds is None else run_configs(
            cfg, hydra_cfg.overrides.task, out, hydra_cfg.job.config.override_dirname.exclude_keys, per_run=PER_RUN)
        for run_cfg in [cfg] if runs is None else [r[0] for r in runs]:
            validate_sagui_config(run_cfg, accelerator=runs is not None)
        dirs = [out] if runs is None else [d for _, d, _ in runs]
        check_run_settings(cfg, "sagui", checkpoints=[d / p / "checkpoint.pt" for d in dirs for p in parts])
    except ConfigError as err:
        restore_hydra_files()  # a refused launch leaves .hydra/ describing the run the directory holds
        raise SystemExit(f"Invalid configuration: {err}") from None
    run_dir = out
    configure_cpu(cfg.threads)
    if runs is not None:
        for run_cfg, d, overrides in runs:
            write_run_files(run_cfg, d, overrides)
        try:
            return train_group(cfg, runs)
        except FileFormatError as err:
            raise SystemExit(f"Refused: {err}") from None
        except GuideRefused as err:  # a guide that fails its check in the student env (stage=student)
            raise SystemExit(f"Refused: {err}") from None
    torch.manual_seed(cfg.seed)
    guide = Path(cfg.guide) if cfg.guide else None
    try:
        if cfg.stage in ("guide", "all"):
            guide = train_guide(cfg, run_dir / "guide")
        if cfg.stage in ("student", "all"):
            return train_student(cfg, guide, run_dir / "student")
    except FileFormatError as err:  # a checkpoint, policy or curves file that is not what it should be
        raise SystemExit(f"Refused: {err}") from None
    except GuideRefused as err:  # a guide that is not safe in the student env
        raise SystemExit(f"Refused: {err}") from None
    return {}


if __name__ == "__main__":
    main()
