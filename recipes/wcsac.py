"""WCSAC / SAC-Lag (chapters 3-4): SAC under a Lagrangian constraint on the cost-CVaR.

    python recipes/wcsac.py env=spy_bimodal critic=iqn alpha=0.1
    python recipes/wcsac.py env=spy_unimodal critic=expected alpha=1.0      # SAC-Lag
    python recipes/wcsac.py algo=sac                                        # unconstrained SAC
    python recipes/wcsac.py -m alpha=0.1,0.5,0.9 seed=0,1,2                 # a sweep
    python recipes/wcsac.py ... resume=true                                 # continue a killed run

Outputs go to the Hydra run directory: ``progress.csv`` and logger files, ``checkpoint.pt``,
``policy.pt``, ``eval.json``, ``episodes.pt`` and ``cost_distribution.png``.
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
from torchrl_safe.training import hydra_support  # noqa: E402,F401  (registers ${run_name:...})
from torchrl_safe.training.guard import exits_on_nonfinite  # noqa: E402
from torchrl_safe.training.run_settings import check_run_settings, restore_hydra_files  # noqa: E402
from torchrl_safe.training.schema import validate_known_keys  # noqa: E402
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


@hydra.main(config_path="../conf", config_name="wcsac", version_base="1.3")
@exits_on_nonfinite
def main(cfg: DictConfig) -> dict:
    # 1. Check every setting before any work starts.
    try:
        validate_known_keys(cfg, "wcsac")
        validate_wcsac_config(cfg)
        check_run_settings(cfg, "wcsac", checkpoints=[Path(HydraConfig.get().runtime.output_dir) / "checkpoint.pt"])
    except ConfigError as err:
        restore_hydra_files()  # a refused launch leaves .hydra/ describing the run the directory holds
        raise SystemExit(f"Invalid configuration: {err}") from None
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    torch.manual_seed(cfg.seed)
    configure_cpu(cfg.threads)
    d = episode_cost_limit(cfg)

    # 2. Env, actor, loss (reward critics + cost critic + weights), optimizer, targets, replay.
    env = build_env(cfg.env, seed=cfg.seed)
    actor, actor_net = build_actor(env, cfg.network)
    loss, d_bar = build_loss(cfg, env, actor)
    optimizer = build_optimizer(loss, cfg.algo.lr)
    target_updater = build_target_updater(loss, cfg.algo.tau)
    replay = build_replay(cfg.schedule.buffer_size, cfg.schedule.batch_size)
    eval_env = build_eval_env(cfg.env, seed=cfg.seed)
    print(f"{cfg.algo.name} critic={cfg.critic.name} alpha={cfg.alpha} on {cfg.env.name}: "
          f"d={d:g}, per-step discounted limit d̄={d_bar:.4f}; run dir {run_dir}")

    # 3. Train: collect, store, update, log, evaluate and checkpoint (resumable).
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
    )
    try:
        trainer.train(resume=cfg.resume)
    except FileFormatError as err:
        raise SystemExit(f"Refused: {err}") from None
    save_policy(run_dir / "policy.pt", actor, "tanh_normal", actor_net, observation_keys=["observation"],
                env=cfg.env.name, frames=trainer.frames)

    # 4. Risk-aware evaluation of the final policy.
    metrics = evaluate_policy(eval_env, actor, cfg.eval_episodes, d, run_dir=run_dir, alpha=cfg.alpha,
                              label=f"{cfg.critic.name} α={cfg.alpha:g}")
    print(format_metrics_table(metrics))
    return metrics


if __name__ == "__main__":
    main()
