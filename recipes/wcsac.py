"""WCSAC / SAC-Lag (chapters 3-4): SAC under a Lagrangian constraint on the cost-CVaR.

    python recipes/wcsac.py env=spy_bimodal critic=iqn alpha=0.1
    python recipes/wcsac.py env=spy_unimodal critic=expected alpha=1.0      # SAC-Lag
    python recipes/wcsac.py algo=sac                                        # unconstrained SAC
    python recipes/wcsac.py -m alpha=0.1,0.5,0.9 seed=0,1,2                 # a sweep
    python recipes/wcsac.py ... resume=true                                 # continue a killed run
    python recipes/wcsac.py env=spy_bimodal critic=iqn alpha=0.1 seeds=[0,1,2,3,4]   # 5 runs, one process
    python recipes/wcsac.py seeds=[0,1,2] alpha=[0.1,0.5,0.9]               # per-run risk levels

Outputs go to the Hydra run directory: ``progress.csv`` and logger files, ``checkpoint.pt``,
``policy.pt``, ``eval.json``, ``episodes.pt`` and ``cost_distribution.png``. With ``seeds=[...]``
(issue 16) the runs train in one process with one batched update
(:class:`~torchrl_safe.objectives.VectorizedWCSAC`), each in its own subdirectory of the run
directory named and laid out as a Hydra multirun's (``recipes/aggregate.py sweep_dir=<run dir>``
summarises them); ``alpha`` and ``cost_limit`` may then be lists with one value per seed.
"""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from torchrl_safe.envs.state import EnvCheckpoint  # noqa: E402
from torchrl_safe.io import FileFormatError  # noqa: E402
from torchrl_safe.modules import collection_policy, save_policy  # noqa: E402
from torchrl_safe.transforms import observation_parts  # noqa: E402
from torchrl_safe.training import hydra_support  # noqa: E402,F401  (registers ${run_name:...})
from torchrl_safe.training.guard import exits_on_nonfinite  # noqa: E402
from torchrl_safe.training.run_settings import check_run_settings, restore_hydra_files  # noqa: E402
from torchrl_safe.training.schema import validate_known_keys  # noqa: E402
from torchrl_safe.training.vectorized import (  # noqa: E402
    VectorizedOffPolicyTrainer,
    capture_stream,
    common_resume_frames,
    run_configs,
    run_stream,
    validate_seeds,
    write_run_files,
)
from torchrl_safe.training import (  # noqa: E402
    ConfigError,
    OffPolicyTrainer,
    RunLogger,
    Schedule,
    build_actor,
    build_env,
    build_eval_env,
    build_loss,
    build_optimizer,
    build_replay,
    build_target_updater,
    configure_cpu,
    episode_cost_limit,
    evaluate_policy,
    resume_frames,
    summary_scalars,
    validate_wcsac_config,
)
from torchrl_safe.evaluation import format_metrics_table  # noqa: E402


def build_run(cfg, run_dir: Path, progress: bool = True) -> dict:
    """Seed, env, actor, loss, optimizer, targets, replay, eval env and trainer of one run."""
    torch.manual_seed(cfg.seed)
    d = episode_cost_limit(cfg)
    env = build_env(cfg.env, seed=cfg.seed)
    actor, actor_net = build_actor(env, cfg.network)
    loss, d_bar = build_loss(cfg, env, actor)
    optimizer = build_optimizer(loss, cfg.algo.lr)
    target_updater = build_target_updater(loss, cfg.algo.tau)
    replay = build_replay(cfg.schedule.buffer_size, cfg.schedule.batch_size)
    eval_env = build_eval_env(cfg.env, seed=cfg.seed)
    print(f"{cfg.algo.name} critic={cfg.critic.name} alpha={cfg.alpha} on {cfg.env.name}: "
          f"d={d:g}, per-step discounted limit d̄={d_bar:.4f}; run dir {run_dir}")
    trainer = OffPolicyTrainer(
        make_env=lambda seed: build_env(cfg.env, seed=seed),
        policy=collection_policy(actor),  # samples like the actor, without its distribution bookkeeping
        loss=loss,
        optimizer=optimizer,
        target_updater=target_updater,
        replay=replay,
        schedule=Schedule.from_config(cfg.total_frames, cfg.schedule),
        run_dir=str(run_dir),
        seed=cfg.seed,
        logger=RunLogger(run_dir, backend=cfg.logger.backend, experiment="wcsac", project=cfg.logger.project,
                         resume_frames=resume_frames(run_dir) if cfg.resume else None),
        evaluate=lambda n: summary_scalars(evaluate_policy(eval_env, actor, n, d, alpha=cfg.alpha)),
        eval_episodes=cfg.schedule.eval_episodes_during_training,
        extra_state={"eval_env": EnvCheckpoint(eval_env)},  # periodic evaluations advance it
        progress=progress,
    )
    return {"cfg": cfg, "run_dir": run_dir, "actor": actor, "actor_net": actor_net, "loss": loss,
            "trainer": trainer, "eval_env": eval_env, "d": d}


def finish_run(run: dict) -> dict:
    """``policy.pt`` and the risk-aware evaluation of the final policy (``eval.json``)."""
    cfg, run_dir = run["cfg"], run["run_dir"]
    save_policy(run_dir / "policy.pt", run["actor"], "tanh_normal", run["actor_net"],
                observation_keys=observation_parts(run["eval_env"]), env=cfg.env.name, frames=run["trainer"].frames)
    metrics = evaluate_policy(run["eval_env"], run["actor"], cfg.eval_episodes, run["d"], run_dir=run_dir,
                              alpha=cfg.alpha, label=f"{cfg.critic.name} α={cfg.alpha:g}")
    print(format_metrics_table(metrics))
    return metrics


@hydra.main(config_path="../conf", config_name="wcsac", version_base="1.3")
@exits_on_nonfinite
def main(cfg: DictConfig) -> dict | list:
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    # 1. Check every setting before any work starts (each run's, with seeds=[...]).
    try:
        validate_known_keys(cfg, "wcsac")
        seeds = validate_seeds(cfg)
        hydra_cfg = HydraConfig.get()
        runs = None if seeds is None else run_configs(
            cfg, hydra_cfg.overrides.task, run_dir, hydra_cfg.job.config.override_dirname.exclude_keys)
        for run_cfg in [cfg] if runs is None else [r[0] for r in runs]:
            validate_wcsac_config(run_cfg, accelerator=runs is not None)
        checkpoints = [run_dir / "checkpoint.pt"] if runs is None else [d / "checkpoint.pt" for _, d, _ in runs]
        check_run_settings(cfg, "wcsac", checkpoints=checkpoints)
    except ConfigError as err:
        restore_hydra_files()  # a refused launch leaves .hydra/ describing the run the directory holds
        raise SystemExit(f"Invalid configuration: {err}") from None
    configure_cpu(cfg.threads)

    if runs is not None:  # S runs in one process: per-run trainers, one batched update
        from torchrl_safe.objectives import VectorizedWCSAC

        for run_cfg, d, overrides in runs:
            write_run_files(run_cfg, d, overrides)
        if cfg.resume:  # before the loggers read each run's checkpoint frames
            try:
                common_resume_frames([d for _, d, _ in runs])
            except FileFormatError as err:
                raise SystemExit(f"Refused: {err}") from None
        built, streams = [], []
        for i, (run_cfg, d, _) in enumerate(runs):
            built.append(build_run(run_cfg, d, progress=i == 0))  # run 0's progress bar
            streams.append(capture_stream())  # run i's random stream: the one its seed started, continued
        # the batched update runs on `device` (batches move there; collection, checkpoints and policy.pt stay on
        # the CPU modules of each run, which the group writes back to)
        group = VectorizedWCSAC([r["loss"] for r in built], lr=cfg.algo.lr, tau=cfg.algo.tau).to(cfg.device)
        try:
            num_envs = len(runs) * int(cfg.env.get("num_envs", 1))
            VectorizedOffPolicyTrainer([r["trainer"] for r in built], group,  # one env [S * num_envs]
                                       make_batched_env=lambda seed: build_env(cfg.env, seed=seed, num_envs=num_envs),
                                       generators=streams).train(resume=cfg.resume)
        except FileFormatError as err:
            raise SystemExit(f"Refused: {err}") from None
        results = []
        for r, g in zip(built, streams):
            with run_stream(g):  # the final evaluation continues the run's own stream
                results.append(finish_run(r))
        return results

    # 2. Env, actor, loss (reward critics + cost critic + weights), optimizer, targets, replay.
    run = build_run(cfg, run_dir)
    # 3. Train: collect, store, update, log, evaluate and checkpoint (resumable).
    try:
        run["trainer"].train(resume=cfg.resume)
    except FileFormatError as err:
        raise SystemExit(f"Refused: {err}") from None
    # 4. Risk-aware evaluation of the final policy.
    return finish_run(run)


if __name__ == "__main__":
    main()
