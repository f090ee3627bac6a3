"""Build the pieces of a recipe from its (validated) config.

Each builder takes plain values or a config node and returns a plain TorchRL object, so a
parameter such as the risk level travels config -> builder -> loss exactly once.
"""

from __future__ import annotations

import torch
from omegaconf import OmegaConf
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs import Compose, EnvBase, RewardSum, TransformedEnv
from torchrl.objectives import SACLoss

from torchrl_safe.conventions import COST_KEY, discounted_cost_limit
from torchrl_safe.envs import make_env
from torchrl_safe.modules import build_state_action_critic, build_tanh_normal_actor
from torchrl_safe.objectives import FusedSoftUpdate, WCSACLoss
from torchrl_safe.objectives.builders import make_cost_critic
from torchrl_safe.replay_storage import CompactTensorStorage
from torchrl_safe.transforms import EpisodeCost


def config_dict(node) -> dict:
    """A config node (OmegaConf or mapping, possibly None) as a plain dict."""
    if OmegaConf.is_config(node):
        return OmegaConf.to_container(node, resolve=True)
    return dict(node or {})


def env_overrides(env_cfg) -> dict:
    """The ``make_env`` keyword overrides of an env config node (``env.overrides``)."""
    return config_dict(env_cfg.get("overrides", {}))


def build_env(
    env_cfg, seed: int, num_envs: int | None = None, extra_transforms=(), *, name: str | None = None,
    reward_transforms=(),
) -> TransformedEnv:
    """``make_env(env.name, ...)`` with episode reward and cost sums (``EpisodeCost``, ``RewardSum``).

    ``reward_transforms`` run before the sums (reward shaping the episode return should count),
    ``extra_transforms`` after them; ``name`` builds another registered env with the same overrides.
    """
    base = make_env(
        name or env_cfg["name"],
        batch_size=num_envs or env_cfg.get("num_envs", 1),
        seed=seed,
        **env_overrides(env_cfg),
    )
    return TransformedEnv(base, Compose(*reward_transforms, EpisodeCost(), RewardSum(), *extra_transforms))


def env_dims(env: EnvBase, observation_key="observation") -> tuple[int, int, torch.Tensor, torch.Tensor]:
    """Observation size, action size and action bounds of ``env``."""
    obs_dim = env.observation_spec[observation_key].shape[-1]
    action_spec = env.full_action_spec[env.action_key]
    return obs_dim, action_spec.shape[-1], action_spec.space.low.reshape(-1, action_spec.shape[-1])[0], \
        action_spec.space.high.reshape(-1, action_spec.shape[-1])[0]


def build_actor(env: EnvBase, network_cfg, observation_key="observation"):
    """A tanh-Gaussian actor for ``env``, and the ``net`` dict that rebuilds it from a policy file."""
    obs_dim, act_dim, low, high = env_dims(env, observation_key)
    net = {
        "observation_dim": obs_dim,
        "action_dim": act_dim,
        "action_low": low.tolist(),
        "action_high": high.tolist(),
        "hidden_sizes": list(network_cfg["hidden_sizes"]),
        "activation": network_cfg.get("activation", "relu"),
        "in_key": observation_key,
    }
    return build_tanh_normal_actor(**net), net


def num_constraints(env: EnvBase) -> int:
    """``M`` of an env whose cost spec is ``[*B, M]`` (1 for a ``[*B]`` cost or none in the spec)."""
    spec = env.observation_spec.get(COST_KEY, None)
    if spec is None or len(spec.shape) != len(env.batch_size) + 1:
        return 1
    return int(spec.shape[-1])


def episode_cost_limit(cfg) -> float:
    """The episode cost limit ``d``: ``cost_limit`` if set, else the env config's."""
    return float(cfg["cost_limit"] if cfg.get("cost_limit") is not None else cfg["env"]["cost_limit"])


def build_loss(cfg, env: EnvBase, actor) -> tuple[torch.nn.Module, float]:
    """The actor-critic loss of ``algo.name`` and the per-step discounted limit it enforces.

    ``sac_lag`` is :class:`WCSACLoss` with the ``critic.name`` cost critic at risk level
    ``alpha`` (the expected critic at ``alpha = 1`` is SAC-Lag); ``sac`` is torchrl's
    :class:`~torchrl.objectives.SACLoss`. An env whose cost is ``[*B, M]`` gets a critic with
    ``M`` outputs and ``M`` safety weights, each held to the same d̄.
    """
    algo, critic_cfg, net_cfg = cfg["algo"], config_dict(cfg["critic"]), cfg["network"]
    obs_dim, act_dim, _, _ = env_dims(env)
    hidden, activation = list(net_cfg["hidden_sizes"]), net_cfg.get("activation", "relu")
    horizon = int(env.max_episode_steps)
    mode = cfg["env"].get("cost_limit_mode", "initial")
    d_bar = discounted_cost_limit(episode_cost_limit(cfg), algo["gamma"], horizon, mode=mode)
    qvalue = build_state_action_critic(obs_dim, act_dim, hidden, activation)
    target_entropy = algo.get("target_entropy", "auto")
    if algo["name"] == "sac":
        loss = SACLoss(
            actor,
            qvalue,
            num_qvalue_nets=algo["num_qvalue_nets"],
            alpha_init=algo["init_entropy_weight"],
            fixed_alpha=algo["fixed_entropy_weight"],
            target_entropy=target_entropy,
            action_spec=env.full_action_spec[env.action_key],
        )
        loss.make_value_estimator(gamma=algo["gamma"])
        return loss, d_bar
    critic_settings = {k: v for k, v in critic_cfg.items() if k != "name"}
    n_constraints = num_constraints(env)
    cost_critic = make_cost_critic(
        critic_cfg["name"], obs_dim, act_dim, hidden, gamma=algo["gamma"], activation=activation,
        n_constraints=n_constraints, **critic_settings
    )
    loss = WCSACLoss(
        actor,
        qvalue,
        cost_critic,
        cost_limit=torch.full((n_constraints,), float(d_bar)),
        alpha=float(cfg["alpha"]),
        gamma=algo["gamma"],
        num_qvalue_nets=algo["num_qvalue_nets"],
        init_entropy_weight=algo["init_entropy_weight"],
        fixed_entropy_weight=algo["fixed_entropy_weight"],
        target_entropy=target_entropy,
        init_safety_weight=critic_cfg.get("init_safety_weight", algo["init_safety_weight"]),
        fixed_safety_weight=bool(critic_cfg.get("fixed_safety_weight", algo.get("fixed_safety_weight", False))),
        damping_scale=critic_cfg.get("damping_scale", 0.0),
        safety_lr_multiplier=critic_cfg.get("safety_lr_multiplier", 1.0),
        safety_actions=algo.get("safety_actions", "buffer"),
        action_dim=act_dim,
    )
    return loss, d_bar


def build_optimizer(loss: torch.nn.Module, lr: float) -> torch.optim.Optimizer:
    """One Adam over every loss parameter (the safety weight in its own, faster, group).

    The fused Adam kernel (one call for all parameters, the same update as the default
    implementation) when every parameter is a floating-point CPU or CUDA tensor.
    """
    groups = loss.param_groups(lr) if hasattr(loss, "param_groups") else [{"params": list(loss.parameters())}]
    params = [p for g in groups for p in g["params"]]
    fused = all(p.is_floating_point() and p.device.type in ("cpu", "cuda") for p in params)
    return torch.optim.Adam(groups, lr=lr, fused=fused or None)


def build_target_updater(loss, tau: float) -> FusedSoftUpdate:
    """Polyak averaging of every ``target_*_params`` of ``loss`` (torchrl's ``SoftUpdate``, fused)."""
    return FusedSoftUpdate(loss, tau=tau)


def build_replay(buffer_size: int, batch_size: int) -> TensorDictReplayBuffer:
    """A uniform tensordict replay buffer in memory (its checkpoint holds the filled rows only)."""
    return TensorDictReplayBuffer(storage=CompactTensorStorage(buffer_size), batch_size=batch_size)
