"""On-policy baselines of chapter 4: PPO-Lagrangian and CPO.

    python recipes/onpolicy.py algo=ppo_lag env=static
    python recipes/onpolicy.py algo=cpo env=pointgoal env.num_envs=10
    python recipes/onpolicy.py algo=ppo_lag epochs=5 steps_per_epoch=4000      # a short run
    python recipes/onpolicy.py ... resume=true                                 # continue a killed run

Defaults are safety-starter-agents' (conf/algo/ppo_lag.yaml, conf/algo/cpo.yaml): a Gaussian
policy with a state-independent log-std (-0.5) and tanh MLPs, full-batch updates once per epoch
of ``steps_per_epoch`` frames collected from ``env.num_envs`` worlds. The cost limit ``d`` is the
undiscounted episode cost limit (the constraint is checked on the measured episode cost).

Outputs go to the Hydra run directory, as ``recipes/wcsac.py``: ``progress.csv`` and logger
files, ``settings.json``, ``checkpoint.pt``, ``policy.pt``, ``eval.json``, ``episodes.pt`` and
``cost_distribution.png``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from torchrl.envs import StepCounter  # noqa: E402
from torchrl.modules import MLP, ValueOperator  # noqa: E402

from torchrl_safe.envs.state import EnvCheckpoint  # noqa: E402
from torchrl_safe.io import FileFormatError  # noqa: E402
from torchrl_safe.modules import GAUSSIAN_POLICY_KIND, build_gaussian_actor, save_policy  # noqa: E402
from torchrl_safe.modules.networks import activation_class  # noqa: E402
from torchrl_safe.objectives.cpo import CPOLoss, CPOUpdater  # noqa: E402
from torchrl_safe.objectives.ppo_lag import PPOLagLoss  # noqa: E402
from torchrl_safe.training import hydra_support  # noqa: E402,F401  (registers ${run_name:...})
from torchrl_safe.training import (  # noqa: E402
    ConfigError,
    RunLogger,
    Schedule,
    build_env,
    build_eval_env,
    configure_cpu,
    episode_cost_limit,
    evaluate_policy,
    resume_frames,
    summary_scalars,
)
from torchrl_safe.training.builders import env_dims, num_constraints  # noqa: E402
from torchrl_safe.training.onpolicy_config import validate_onpolicy_config  # noqa: E402
from torchrl_safe.training.guard import exits_on_nonfinite  # noqa: E402
from torchrl_safe.training.on_policy import CPOTrainStep, OnPolicyTrainer, PPOLagUpdater, RolloutHolder  # noqa: E402
from torchrl_safe.training.run_settings import check_run_settings, restore_hydra_files  # noqa: E402
from torchrl_safe.training.schema import validate_known_keys  # noqa: E402
from torchrl_safe.evaluation import format_metrics_table  # noqa: E402
from torchrl_safe.transforms import observation_parts  # noqa: E402

def build_agent(cfg, env):
    """The actor, the loss and its per-epoch updater for ``algo.name``; and the actor's ``net`` dict."""
    algo = cfg["algo"]
    obs_dim, act_dim, low, high = env_dims(env)
    hidden = list(algo["hidden_sizes"] if algo.get("hidden_sizes") is not None else cfg["network"]["hidden_sizes"])
    net = {"observation_dim": obs_dim, "action_dim": act_dim, "hidden_sizes": hidden,
           "activation": algo["activation"], "log_std_init": float(algo["log_std_init"]), "zero_init_mean": False,
           "action_low": low.tolist(), "action_high": high.tolist()}
    actor = build_gaussian_actor(**net)
    m = num_constraints(env)

    def value_net(out_key, outputs):
        mlp = MLP(in_features=obs_dim, out_features=outputs, num_cells=hidden,
                  activation_class=activation_class(algo["activation"]))
        return ValueOperator(mlp, in_keys=["observation"], out_keys=[out_key])

    critic, cost_critic = value_net("state_value", 1), value_net("cost_value", m)
    d = episode_cost_limit(cfg)
    gaes = {k: float(algo[k]) for k in ("gamma", "lmbda", "cost_gamma", "cost_lmbda")}
    if algo["name"] == "ppo_lag":
        loss = PPOLagLoss(actor, critic, cost_critic, cost_limit=[d] * m, clip_epsilon=float(algo["clip_epsilon"]),
                          penalty_init=float(algo["penalty_init"]), multiplier=algo["multiplier"],
                          penalty_form=algo["penalty_form"], entropy_coeff=float(algo["entropy_coeff"]), **gaes)
        updater = PPOLagUpdater(loss, pi_lr=float(algo["pi_lr"]), vf_lr=float(algo["vf_lr"]),
                                penalty_lr=float(algo["penalty_lr"]), train_pi_iters=int(algo["train_pi_iters"]),
                                train_v_iters=int(algo["train_v_iters"]), target_kl=float(algo["target_kl"]),
                                kl_margin=float(algo["kl_margin"]))
    else:
        if m != 1:
            raise ConfigError(f"algo=cpo is not allowed with env={cfg['env']['name']}: its cost has {m} constraints "
                              "and CPO's closed-form step takes one; use algo=ppo_lag.")
        loss = CPOLoss(actor, critic, cost_critic, cost_limit=d, **gaes)
        step = CPOUpdater(loss, target_kl=float(algo["target_kl"]), damping=float(algo["damping"]),
                          cg_iters=int(algo["cg_iters"]), backtrack_coeff=float(algo["backtrack_coeff"]),
                          backtrack_iters=int(algo["backtrack_iters"]))
        updater = CPOTrainStep(loss, step, vf_lr=float(algo["vf_lr"]), train_v_iters=int(algo["train_v_iters"]))
    return actor, loss, updater, net


def make_train_env(cfg, seed: int):
    return build_env(cfg["env"], seed=seed, extra_transforms=(StepCounter(),))


def run(cfg, run_dir, progress: bool = True) -> dict:
    """Train and evaluate with a validated ``cfg`` (a plain dict or config) in ``run_dir``."""
    run_dir = Path(run_dir)
    if OmegaConf.is_config(cfg):
        plain = OmegaConf.to_container(cfg, resolve=False)
        plain.pop("hydra", None)  # (a composed config's hydra node does not resolve outside a run)
        cfg = OmegaConf.to_container(OmegaConf.create(plain), resolve=True)
    torch.manual_seed(cfg["seed"])
    configure_cpu(cfg["threads"])
    d = episode_cost_limit(cfg)
    env = make_train_env(cfg, cfg["seed"])
    actor, loss, updater, net = build_agent(cfg, env)
    eval_env = build_eval_env(cfg["env"], seed=cfg["seed"])
    steps = int(cfg["steps_per_epoch"])
    total = steps * int(cfg["epochs"])
    schedule = Schedule(total_frames=total, frames_per_batch=steps, updates_per_batch=1, batch_size=1,
                        init_random_frames=0, update_after=0, log_every=steps,
                        eval_every=steps * int(cfg["eval_every_epochs"]),
                        checkpoint_every=steps * int(cfg["checkpoint_every_epochs"]))
    name = cfg["algo"]["name"]
    print(f"{name} on {cfg['env']['name']}: d={d:g}, {cfg['epochs']} epochs x {steps} steps "
          f"({cfg['env']['num_envs']} worlds); run dir {run_dir}")
    start_frames = resume_frames(run_dir) if cfg["resume"] else None
    trainer = OnPolicyTrainer(
        make_env=lambda seed: make_train_env(cfg, seed),
        policy=actor,
        loss=loss,
        optimizer=updater,
        target_updater=None,
        replay=RolloutHolder(cfg["env"]["num_envs"]),
        schedule=schedule,
        run_dir=str(run_dir),
        seed=cfg["seed"],
        logger=RunLogger(run_dir, backend=cfg["logger"]["backend"], experiment="onpolicy",
                         project=cfg["logger"]["project"], resume_frames=start_frames),
        evaluate=lambda n: summary_scalars(evaluate_policy(eval_env, actor, n, d, exploration=cfg["eval_exploration"])),
        eval_episodes=cfg["eval_episodes_during_training"],
        extra_state={"eval_env": EnvCheckpoint(eval_env)},
        progress=progress,
        postfix={"ν": "penalty", "case": "optim_case"},
    )
    try:
        trainer.train(resume=cfg["resume"])
    except FileFormatError as err:
        raise SystemExit(f"Refused: {err}") from None
    save_policy(run_dir / "policy.pt", actor, GAUSSIAN_POLICY_KIND, net, observation_keys=observation_parts(eval_env),
                env=cfg["env"]["name"], algo=name, frames=trainer.frames)
    metrics = evaluate_policy(eval_env, actor, cfg["eval_episodes"], d, run_dir=run_dir, label=name,
                              exploration=cfg["eval_exploration"])
    print(format_metrics_table(metrics))
    return metrics


@hydra.main(config_path="../conf", config_name="onpolicy", version_base="1.3")
@exits_on_nonfinite
def main(cfg: DictConfig) -> dict:
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    try:
        validate_known_keys(cfg, "onpolicy")
        validate_onpolicy_config(cfg)
        check_run_settings(cfg, "onpolicy", checkpoints=[run_dir / "checkpoint.pt"])
    except ConfigError as err:
        restore_hydra_files()
        raise SystemExit(f"Invalid configuration: {err}") from None
    try:
        return run(cfg, run_dir)
    except ConfigError as err:  # a setting that only the built env can check (CPO's single constraint)
        raise SystemExit(f"Invalid configuration: {err}") from None


if __name__ == "__main__":
    main()
