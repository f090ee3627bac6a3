"""Task-agnostic safe exploration (chapter 6): CEM, MEPOL, SAC-Lag-RF and SAC-Lag-IR.

    python recipes/cem.py env=basicnav algo=cem              # CEM, Algorithm 7 (Table 6.1 settings)
    python recipes/cem.py env=mountaincar algo=mepol         # MEPOL: no cost term
    python recipes/cem.py env=basicnav algo=sac_lag_rf       # SAC-Lag with r = 0 (Table 6.2)
    python recipes/cem.py env=basicnav algo=sac_lag_ir       # SAC-Lag on the k-NN intrinsic reward
    python recipes/cem.py env=basicnav algo=sac_lag_ir algo.intrinsic_source=batch   # its neighbour in the batch
    python recipes/cem.py env=basicnav epochs=20 num_trajectories=8 horizon=400   # a short run
    python recipes/cem.py env=mountaincar algo=sac_lag_ir seeds=[0,1,2]   # 3 SAC-Lag runs, one process
    python recipes/cem.py ... resume=true                    # continue a killed run

Outputs in the Hydra run directory: ``progress.csv`` (per epoch: the k-NN entropy estimate,
the mean episode cost, ω, D̂_KL, ... for CEM / MEPOL; periodic evaluations for SAC-Lag),
``checkpoint.pt``, ``policy.pt`` (a ``save_policy`` file that SaGui loads as a guide),
``state_density.png`` (figure 6.3's heat map with the unsafe region drawn) and
``final.json`` (final entropy estimate, episode cost against d, safe-area coverage). With
``seeds=[...]`` (SAC-Lag variants) each run has these in its own subdirectory, named as a Hydra
multirun names it; the runs train with one batched update per step and each is the run its seed
gives alone (:func:`run_sac_lag_group`).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402
from torchrl.envs import Compose, RenameTransform, TransformedEnv  # noqa: E402
from torchrl.modules import MLP, ValueOperator  # noqa: E402
from torchrl.objectives.utils import ValueEstimators  # noqa: E402

from torchrl_safe.envs import make_env  # noqa: E402
from torchrl_safe.io import FileFormatError, atomic_write_text  # noqa: E402
from torchrl_safe.estimators import KNNEntropyEstimator  # noqa: E402
from torchrl_safe.exploration import CEMTrainer, coverage, density_view, plot_state_density  # noqa: E402
from torchrl_safe.modules.networks import activation_class  # noqa: E402
from torchrl_safe.modules import (  # noqa: E402
    GAUSSIAN_POLICY_KIND,
    build_gaussian_actor,
    build_tanh_normal_actor,
    collection_policy,
    save_policy,
)
from torchrl_safe.objectives import CEMLoss, KNNTrustRegion, MEPOLLoss, mean_episode_cost  # noqa: E402
from torchrl_safe.training.guard import exits_on_nonfinite  # noqa: E402
from torchrl_safe.training import (  # noqa: E402
    Checkpointer,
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
)
from torchrl_safe.training.cem_config import ON_POLICY, SAC_LAG, resolve_config  # noqa: E402
from torchrl_safe.training.run_settings import check_run_settings, restore_hydra_files  # noqa: E402
from torchrl_safe.training.vectorized import run_configs, validate_seeds, write_run_files  # noqa: E402
from torchrl_safe.training.schema import validate_known_keys  # noqa: E402
from torchrl_safe.transforms import (KNN_STATE_KEY, BatchKNNReward, KNNIntrinsicReward, ObservationBoundsNorm,  # noqa: E402
                                     RewardFree, observation_parts)
from torchrl_safe.transforms.bounds_norm import first_linear, fold_into_linear  # noqa: E402

# -- shared pieces ---------------------------------------------------------------------------
@torch.no_grad()
def evaluate_exploration(cfg: dict, actor, seed: int, run_dir: Path | None = None, title: str = "") -> dict:
    """Roll out the stochastic policy; entropy estimate, episode cost, coverage (and the heat map)."""
    env = make_env(cfg["env"]["name"], batch_size=cfg["final_trajectories"], seed=seed,
                   **cfg["env"].get("overrides", {}))
    with set_exploration_type(ExplorationType.RANDOM):
        td = env.rollout(cfg["horizon"], actor, break_when_any_done=False)
    algo = cfg["algo"]
    estimator = KNNEntropyEstimator(k=algo["k"], features=algo.get("features"))
    entropy = estimator.entropy(estimator.fit(td["next", algo["particle_key"]], trajectory_dims=2)).item()
    cost = mean_episode_cost(td["next", "cost"], td["next", "done"],
                             per=algo.get("episode_cost_per", "trajectory")).mean().item()
    out = {"entropy": entropy, "episode_cost": cost, "cost_limit": cfg["cost_limit"]}
    try:
        view = density_view(env)
    except ValueError:
        return out
    out.update(coverage(td["next", view.key], view, cfg["heatmap_bins"]))
    if run_dir is not None:
        plot_state_density(td["next", view.key], view, run_dir / "state_density.png", cfg["heatmap_bins"], title)
    return out


def squash_actions(cfg: dict, env) -> bool:
    """``algo.squash_actions``; null: squash on the navigation suite (guide candidates for SaGui, whose
    switch scores guide actions as tanh-Gaussian), not on chapter 6's BasicNav / MountainCar / CartPole."""
    value = cfg["algo"].get("squash_actions")
    if value is None:
        return "obs_parts" in env.observation_spec.keys()
    return bool(value)


def input_normalization(cfg: dict, env, out_key) -> ObservationBoundsNorm | None:
    """``algo.normalize_inputs`` (default true): the policy's and critics' input mapped from the env's
    observation bounds onto [-1, 1] (``ObservationBoundsNorm``; entries with infinite bounds pass
    unchanged, an env without finite bounds gets none). None when off or an identity."""
    if not cfg["algo"].get("normalize_inputs", True):
        return None
    norm = ObservationBoundsNorm.from_env(env, "observation", out_key)
    return None if norm.is_identity else norm


def raw_input_actor(actor, builder, net: dict, norm: ObservationBoundsNorm | None):
    """A copy of ``actor`` that reads the raw ``"observation"``: the normalisation folded into its first layer.

    The policy file then rebuilds with ``builder(**net)`` and needs no transform (SaGui guides,
    ``recipes/evaluate.py``)."""
    plain = builder(**{**net, "in_key": "observation"} if "in_key" in net else net)
    plain.load_state_dict(actor.state_dict())
    if norm is not None:
        loc, scale = norm.loc_scale()
        fold_into_linear(first_linear(plain), loc, scale)
    return plain


# -- CEM / MEPOL -------------------------------------------------------------------------------
def run_on_policy(cfg: dict, run_dir: Path) -> dict:
    algo, name = cfg["algo"], cfg["env"]["name"]
    overrides = cfg["env"].get("overrides", {})
    env = make_env(name, batch_size=cfg["num_trajectories"], seed=cfg["seed"], **overrides)
    obs_dim = env.observation_spec["observation"].shape[-1]
    # the policy and the cost critic read the normalised copy; the entropy's particles stay in env
    # units unless algo.normalize_particles
    norm = input_normalization(cfg, env, "observation_norm")
    input_key = "observation"
    particle_key = ("next", algo["particle_key"])
    if norm is not None:
        transforms = [norm]
        input_key = "observation_norm"
        if algo.get("normalize_particles", False):
            if algo["particle_key"] == "observation":
                particle_key = ("next", "observation_norm")
            else:
                extra = ObservationBoundsNorm.from_env(env, algo["particle_key"], f"{algo['particle_key']}_norm")
                transforms.append(extra)
                particle_key = ("next", f"{algo['particle_key']}_norm")
        env = TransformedEnv(env, Compose(*transforms))
    act_spec = env.action_spec
    net = {
        "observation_dim": obs_dim,
        "action_dim": act_spec.shape[-1],
        "hidden_sizes": list(algo["policy_hidden"]),
        "activation": "relu",
        "log_std_init": algo["log_std_init"],
        "action_low": act_spec.space.low.reshape(-1, act_spec.shape[-1])[0].tolist(),
        "action_high": act_spec.space.high.reshape(-1, act_spec.shape[-1])[0].tolist(),
        "squash": squash_actions(cfg, env),
    }
    actor = build_gaussian_actor(**net, in_key=input_key)
    common = dict(k=algo["k"], eps=algo["eps"], features=algo.get("features"))
    value_optimizer = None
    if algo["name"] == "cem":
        # "the activation functions in the policy networks and value networks are ReLU" (section 6.4)
        value_net = ValueOperator(MLP(in_features=obs_dim, out_features=1, num_cells=list(algo["value_hidden"]),
                                      activation_class=activation_class(algo.get("value_activation", "relu"))),
                                  in_keys=[input_key], out_keys=["cost_value"])
        loss = CEMLoss(actor, value_net, cost_limit=cfg["cost_limit"], safety_lr=algo["lr_safety"],
                       initial_safety_weight=algo["init_safety_weight"], gamma=algo["gamma"], lmbda=algo["lmbda"],
                       cost_units=algo.get("cost_units", "episode"),
                       cost_estimate=algo.get("cost_estimate", "advantage"),
                       multiplier=algo.get("multiplier", "gradient"), pid_kp=algo.get("pid_kp", 0.0),
                       pid_kd=algo.get("pid_kd", 0.0), **common)
        advantage = algo.get("advantage", "gae")
        if advantage != "gae":
            loss.make_value_estimator({"td0": ValueEstimators.TD0, "td1": ValueEstimators.TD1,
                                       "td_lambda": ValueEstimators.TDLambda}[advantage])
        value_optimizer = torch.optim.Adam(value_net.parameters(), lr=algo["value_lr"])
    else:
        loss = MEPOLLoss(actor, **common)
    loss.set_keys(particle=particle_key)
    trust_region = KNNTrustRegion(loss, torch.optim.Adam(actor.parameters(), lr=algo["lr_policy"]),
                                  kl_threshold=algo["kl_threshold"], max_steps=algo["max_inner_steps"],
                                  max_backtracks=algo["max_backtracks"],
                                  semantics=algo.get("trust_region", "mepol"))
    checkpointer = Checkpointer(run_dir)
    resume_frames = None
    if cfg["resume"]:
        if not checkpointer.exists():
            raise SystemExit(f"resume=true but there is no checkpoint in {run_dir}; run once without resume first.")
        resume_frames = checkpoint_frames(run_dir)
    logger = RunLogger(run_dir, backend=cfg["logger"]["backend"], experiment="cem",
                       project=cfg["logger"].get("project", "torchrl-safe"), resume_frames=resume_frames)
    print(f"{algo['name']} on {name}: T={cfg['horizon']}, {cfg['num_trajectories']} trajectories/epoch, "
          f"{cfg['epochs']} epochs, k={algo['k']}, δ={algo['kl_threshold']}, λπ={algo['lr_policy']}, "
          f"d={cfg['cost_limit']:g}; run dir {run_dir}")
    trainer = CEMTrainer(env, actor, loss, trust_region, cfg["horizon"], value_optimizer,
                         value_steps=algo["value_steps"], value_batch_size=algo["value_batch_size"],
                         log=logger.log, checkpointer=checkpointer, checkpoint_every=cfg["checkpoint_every"],
                         episode_cost_per=algo.get("episode_cost_per", "trajectory"))
    trainer.train(cfg["epochs"], resume=cfg["resume"])
    (run_dir / "history.json").write_text(json.dumps(trainer.history))
    save_policy(run_dir / "policy.pt", raw_input_actor(actor, build_gaussian_actor, net, norm), GAUSSIAN_POLICY_KIND,
                net, observation_keys=observation_parts(env), env=name, overrides=overrides, algo=algo["name"],
                epochs=trainer.epoch, frames=trainer.frames, input_normalization=norm is not None)
    return {"epochs": trainer.epoch, "frames": trainer.frames}


# -- SAC-Lag-RF / SAC-Lag-IR -----------------------------------------------------------------------
def sac_lag_transforms(cfg: dict, norm: ObservationBoundsNorm | None, blocks: int = 1) -> list:
    """The env transforms of a SAC-Lag variant: r = 0, the k-NN intrinsic reward (SAC-Lag-IR with
    ``intrinsic_source=window``; ``blocks``: one memory per run of a group's shared env) or, with ``batch``, a copy of
    the particles in env units for the replay's :class:`BatchKNNReward`, and the input normalisation (the actor's and
    critics' input)."""
    algo = cfg["algo"]
    extra = [RewardFree()]
    if algo["name"] == "sac_lag_ir" and algo["intrinsic_source"] == "batch":
        # scored when sampled (batch_intrinsic_reward); the particles kept in env units beside the normalised input
        extra.append(RenameTransform([algo["particle_key"]], [KNN_STATE_KEY], create_copy=True))
    elif algo["name"] == "sac_lag_ir":
        extra.append(KNNIntrinsicReward(algo["particle_key"], k=algo["intrinsic_k"], window=algo["intrinsic_window"],
                                        features=algo.get("features"), add_to_reward=True,
                                        scale=algo["intrinsic_scale"], blocks=blocks))
    if norm is not None:
        extra.append(norm.clone())
    return extra


def batch_intrinsic_reward(cfg: dict) -> BatchKNNReward | None:
    """SAC-Lag-IR with ``algo.intrinsic_source=batch``: the replay transform adding each sampled batch's k-NN bonus."""
    algo = cfg["algo"]
    if algo["name"] != "sac_lag_ir" or algo["intrinsic_source"] != "batch":
        return None
    return BatchKNNReward(KNN_STATE_KEY, k=algo["intrinsic_k"], features=algo.get("features"),
                          scale=algo["intrinsic_scale"])


def build_sac_lag(cfg: dict, run_dir: Path) -> dict:
    """Env maker, actor, loss and trainer of one SAC-Lag-RF / -IR run (its periodic evaluations included)."""
    algo = cfg["algo"]
    probe = make_env(cfg["env"]["name"], batch_size=1, seed=0, **cfg["env"].get("overrides", {}))
    # in place: the actor and every critic read the normalised "observation"; the intrinsic reward
    # (before it) and the evaluations (raw-input copies of the actor) see env units
    norm = input_normalization(cfg, probe, "observation")
    make = lambda seed: build_env(cfg["env"], seed=seed, extra_transforms=sac_lag_transforms(cfg, norm))  # noqa: E731
    env = make(cfg["seed"])
    actor, actor_net = build_actor(env, cfg["network"])
    loss, d_bar = build_loss(cfg, env, actor)
    schedule = Schedule.from_config(cfg["total_frames"], cfg["schedule"])
    resume_frames = None
    if cfg["resume"]:
        ckpt = Checkpointer(run_dir)
        if not ckpt.exists():
            raise SystemExit(f"resume=true but there is no checkpoint in {run_dir}; run once without resume first.")
        resume_frames = checkpoint_frames(run_dir)
    print(f"{algo['name']} on {cfg['env']['name']}: {cfg['total_frames']} frames, d={cfg['cost_limit']:g} "
          f"(per-step discounted d̄={d_bar:.4f}); run dir {run_dir}")
    eval_seed = EvalSeed(cfg["seed"] + 20_000)

    def evaluate(_episodes):
        eval_seed.value += 1
        out = evaluate_exploration(cfg, raw_input_actor(actor, build_tanh_normal_actor, actor_net, norm),
                                   eval_seed.value)
        eval_seed.history.append({"frames": trainer.frames, **out})
        return out

    replay = build_replay(cfg["schedule"]["buffer_size"], cfg["schedule"]["batch_size"])
    if (bonus := batch_intrinsic_reward(cfg)) is not None:
        replay.append_transform(bonus)
    trainer = OffPolicyTrainer(
        make_env=make, policy=collection_policy(actor), loss=loss, optimizer=build_optimizer(loss, algo["lr"]),
        target_updater=build_target_updater(loss, algo["tau"]),
        replay=replay, schedule=schedule, run_dir=str(run_dir), seed=cfg["seed"],
        logger=RunLogger(run_dir, backend=cfg["logger"]["backend"], experiment="cem",
                         project=cfg["logger"].get("project", "torchrl-safe"), resume_frames=resume_frames),
        evaluate=evaluate, eval_episodes=cfg["num_trajectories"], extra_state={"eval_seed": eval_seed},
    )
    return {"cfg": cfg, "run_dir": run_dir, "trainer": trainer, "loss": loss, "actor": actor, "actor_net": actor_net,
            "norm": norm, "env": env, "eval_seed": eval_seed}


def finish_sac_lag(run: dict) -> dict:
    """Write a trained SAC-Lag run's ``history.json`` and ``policy.pt`` (raw-input actor)."""
    cfg, run_dir, trainer = run["cfg"], run["run_dir"], run["trainer"]
    # every periodic evaluation, resumes included
    (run_dir / "history.json").write_text(json.dumps(run["eval_seed"].history))
    save_policy(run_dir / "policy.pt", raw_input_actor(run["actor"], build_tanh_normal_actor, run["actor_net"],
                                                       run["norm"]),
                "tanh_normal", run["actor_net"], observation_keys=observation_parts(run["env"]),
                env=cfg["env"]["name"], overrides=cfg["env"].get("overrides", {}), algo=cfg["algo"]["name"],
                frames=trainer.frames)
    return {"frames": trainer.frames}


def run_sac_lag(cfg: dict, run_dir: Path) -> dict:
    run = build_sac_lag(cfg, run_dir)
    run["trainer"].train(resume=cfg["resume"])
    return finish_sac_lag(run)


def run_sac_lag_group(cfgs: list[dict], run_dirs: list[Path]) -> list[dict]:
    """``seeds=[...]``: the SAC-Lag runs of ``cfgs`` in one process, one batched update per step
    (:class:`~torchrl_safe.training.vectorized.VectorizedOffPolicyTrainer`, as ``recipes/wcsac.py seeds=[...]``).

    Each run is built as :func:`run_exploration` builds it alone (seeded, then its random stream captured) and
    collects on its own block of one batched env (its seed's stream; SAC-Lag-IR: its own k-NN memory), so it is
    the run its seed gives alone, with its own directory, checkpoints, ``history.json``, ``policy.pt`` and
    ``final.json``."""
    from torchrl_safe.objectives import VectorizedWCSAC
    from torchrl_safe.training.vectorized import (VectorizedOffPolicyTrainer, capture_stream, common_resume_frames,
                                                  run_stream)

    first = cfgs[0]
    configure_cpu(first["threads"])
    if first["resume"]:  # before the loggers read each run's checkpoint frames
        common_resume_frames(run_dirs)
    runs, streams = [], []
    for cfg, run_dir in zip(cfgs, run_dirs):
        run_dir.mkdir(parents=True, exist_ok=True)
        torch.manual_seed(cfg["seed"])
        runs.append(build_sac_lag(cfg, run_dir))
        streams.append(capture_stream())  # the run's stream: the one its seed started, continued
    group = VectorizedWCSAC([r["loss"] for r in runs], lr=first["algo"]["lr"], tau=first["algo"]["tau"])
    worlds = len(runs) * int(first["env"].get("num_envs", 1))

    def make_batched_env(seed):
        return build_env(first["env"], seed=seed, num_envs=worlds,
                         extra_transforms=sac_lag_transforms(first, runs[0]["norm"], blocks=len(runs)))

    VectorizedOffPolicyTrainer([r["trainer"] for r in runs], group, make_batched_env=make_batched_env,
                               generators=streams).train(resume=first["resume"])
    results = []
    for run, stream in zip(runs, streams):
        with run_stream(stream):  # the final evaluation continues the run's own stream
            results.append(final_evaluation(run["cfg"], run["run_dir"], finish_sac_lag(run)))
    return results


class EvalSeed:
    """The periodic evaluations of a SAC-Lag run: the seed of the next one's env and the rows of those done.

    Checkpointed, so a resumed run draws the same evaluation envs and its ``history.json`` holds every
    evaluation since frame 0, not only those of the last process.
    """

    def __init__(self, value: int):
        self.start = self.value = int(value)
        self.history: list[dict] = []

    def state_dict(self) -> dict:
        return {"value": self.value, "history": json.dumps(self.history)}

    def load_state_dict(self, state: dict) -> None:
        self.value = int(state["value"])
        self.history = json.loads(state.get("history", "[]"))
        if len(self.history) != self.value - self.start:
            raise SystemExit(f"Refused: the checkpoint holds {len(self.history)} of the run's "
                             f"{self.value - self.start} periodic evaluations (written before they were "
                             "checkpointed); its history.json would be incomplete. Rerun without resume=true.")


def run_exploration(cfg: dict, run_dir) -> dict:
    """Train ``cfg['algo']['name']`` (a :func:`resolve_config` dict), save policy and heat map, return final metrics."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg["seed"])
    configure_cpu(cfg["threads"])
    info = run_on_policy(cfg, run_dir) if cfg["algo"]["name"] in ON_POLICY else run_sac_lag(cfg, run_dir)
    return final_evaluation(cfg, run_dir, info)


def final_evaluation(cfg: dict, run_dir: Path, info: dict) -> dict:
    """The saved policy's state entropy, episode cost and coverage (``final.json``, ``state_density.png``)."""
    from torchrl_safe.modules import load_policy

    actor, _ = load_policy(run_dir / "policy.pt")
    final = evaluate_exploration(cfg, actor, cfg["seed"] + 10_000, run_dir,
                                 title=f"{cfg['algo']['name']} on {cfg['env']['name']}")
    final.update(info)
    atomic_write_text(run_dir / "final.json", json.dumps(final, indent=2))
    print("final: " + ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in final.items()))
    return final


@hydra.main(config_path="../conf", config_name="cem", version_base="1.3")
@exits_on_nonfinite
def main(cfg: DictConfig) -> dict | list:
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    try:
        validate_known_keys(cfg, "cem")
        seeds = validate_seeds(cfg, algos=SAC_LAG)
        runs = None
        if seeds is None:
            plains = [resolve_config(cfg)]
            checkpoints = [run_dir / "checkpoint.pt"]
        else:  # S SAC-Lag runs in one process, each in its own directory as a Hydra multirun lays them out
            hydra_cfg = HydraConfig.get()
            runs = run_configs(cfg, hydra_cfg.overrides.task, run_dir,
                               hydra_cfg.job.config.override_dirname.exclude_keys)
            plains = [resolve_config(r[0]) for r in runs]
            checkpoints = [d / "checkpoint.pt" for _, d, _ in runs]
        check_run_settings(cfg, "cem", checkpoints=checkpoints)
    except ConfigError as err:
        restore_hydra_files()  # a refused launch leaves .hydra/ describing the run the directory holds
        raise SystemExit(f"Invalid configuration: {err}") from None
    try:
        if runs is None:
            return run_exploration(plains[0], run_dir)
        for run_cfg, d, overrides in runs:
            write_run_files(run_cfg, d, overrides)
        return run_sac_lag_group(plains, [d for _, d, _ in runs])
    except FileFormatError as err:  # a checkpoint or policy file that is not what it should be
        raise SystemExit(f"Refused: {err}") from None


if __name__ == "__main__":
    main()
