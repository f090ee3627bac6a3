"""The settings of chapter 6's recipe (``recipes/cem.py``: CEM, MEPOL, SAC-Lag-RF, SAC-Lag-IR), checked and completed.

:func:`resolve_config` checks every setting before any work starts (raising
:class:`~torchrl_safe.training.config.ConfigError` with the setting, its value and what is allowed) and fills the
null ones from the env's column of Table 6.1 (``torchrl_safe.objectives.TABLE_6_1``).
"""

from __future__ import annotations

from omegaconf import OmegaConf

from torchrl_safe.envs import available_envs, make_env
from torchrl_safe.objectives import TABLE_6_1, CEMLoss, KNNTrustRegion
from torchrl_safe.training.config import (
    ConfigError,
    reject_nonfinite,
    require_bool,
    require_choice,
    require_cost_limit,
    require_device,
    require_int_list,
    require_number,
    validate_critic,
    validate_network,
    validate_sac_algo,
    validate_schedule,
)
from torchrl_safe.training.schema import validate_env_overrides

ALGOS = ("cem", "mepol", "sac_lag_rf", "sac_lag_ir")
ON_POLICY = ("cem", "mepol")
SAC_LAG = ("sac_lag_rf", "sac_lag_ir")  # seeds=[...] trains these as one vectorized group
TABLE_FALLBACK = "pointgoal"  # envs without a Table 6.1 column take the navigation settings


def resolve_config(cfg) -> dict:
    """Validate ``cfg`` and fill its null settings from Table 6.1; returns a plain dict."""
    plain = OmegaConf.to_container(cfg, resolve=True) if OmegaConf.is_config(cfg) else dict(cfg)
    plain.pop("hydra", None)
    name = require_choice(plain, "env.name", available_envs())
    algo_name = require_choice(plain, "algo.name", ALGOS)
    require_choice(plain, "logger.backend", ("csv", "tensorboard", "wandb", "none"))
    require_number(plain, "seed", low=0, integer=True)
    require_number(plain, "num_trajectories", low=1, integer=True)
    require_number(plain, "epochs", low=1, integer=True, allow_none=True)
    require_number(plain, "horizon", low=2, integer=True, allow_none=True)
    require_cost_limit(plain, "cost_limit", allow_none=True)
    require_cost_limit(plain, "env.cost_limit")
    require_number(plain, "heatmap_bins", low=2, integer=True)
    require_number(plain, "checkpoint_every", low=1, integer=True)
    require_number(plain, "threads", low=1, integer=True)
    require_number(plain, "final_trajectories", low=1, integer=True, allow_none=True)
    require_bool(plain, "resume")
    require_device(plain)
    require_number(plain, "algo.k", low=1, integer=True, allow_none=True)
    require_int_list(plain, "algo.features", low=0, allow_none=True)
    if plain["algo"].get("particle_key") is not None and not isinstance(plain["algo"]["particle_key"], str):
        raise ConfigError(f"algo.particle_key={plain['algo']['particle_key']!r} is not allowed: it must be an "
                          "observation key (a string) or null.")
    if algo_name in ON_POLICY and plain.get("total_frames") is not None:
        raise ConfigError(f"total_frames={plain['total_frames']!r} is not allowed with algo={algo_name}: its length "
                          "is epochs x num_trajectories x horizon; leave total_frames null (it sets the SAC-Lag "
                          "variants' frames).")
    require_number(plain, "total_frames", low=1, integer=True, allow_none=True)
    validate_env_overrides(name, plain["env"].get("overrides"))
    table = TABLE_6_1.get(name)
    if table is None:
        print(f"env={name} has no column in Table 6.1: its null settings take the {TABLE_FALLBACK} column.")
        table = TABLE_6_1[TABLE_FALLBACK]
    overrides = plain["env"].setdefault("overrides", {}) or {}
    plain["env"]["overrides"] = overrides
    probe = make_env(name, batch_size=1, seed=0, **overrides)
    if plain["horizon"] is not None and plain["horizon"] != probe.max_episode_steps:
        # a shorter (or longer) T: the env's episodes follow it, so that every trajectory is one episode
        overrides["max_episode_steps"] = plain["horizon"]
        try:
            probe = make_env(name, batch_size=1, seed=0, **overrides)
        except TypeError:
            raise ConfigError(f"horizon={plain['horizon']} is not allowed for env={name}: its episode length "
                              "cannot be changed (leave horizon null).") from None
    plain["epochs"] = plain["epochs"] or table["epochs"]
    plain["horizon"] = int(probe.max_episode_steps)
    plain["cost_limit"] = float(plain["cost_limit"] if plain["cost_limit"] is not None else plain["env"]["cost_limit"])
    if plain.get("final_trajectories") is None:
        plain["final_trajectories"] = plain["num_trajectories"]
    algo = plain["algo"]
    if algo.get("k") is None:
        algo["k"] = table["k"]
    if algo.get("particle_key") is None:
        # the library's choice: the 2-D position where the env has one (BasicNav: the whole state; the
        # navigation suite: not the text's 36-D / 56-D observation, which particle_key=observation selects)
        algo["particle_key"] = "agent_pos" if "agent_pos" in probe.observation_spec.keys() else "observation"
    if algo["particle_key"] not in probe.observation_spec.keys(True, True):
        raise ConfigError(f"algo.particle_key={algo['particle_key']!r} is not an observation of env={name}; "
                          f"allowed: {list(probe.observation_spec.keys(True, True))}.")
    features = algo.get("features")
    width = probe.observation_spec[algo["particle_key"]].shape[-1]
    if features is not None and any(f >= width for f in features):
        raise ConfigError(f"algo.features={features} is not allowed: {algo['particle_key']} of env={name} has "
                          f"{width} entries, so the indices must lie in [0, {width - 1}].")
    n_particles = plain["num_trajectories"] * plain["horizon"]
    if algo["k"] >= n_particles:
        raise ConfigError(f"algo.k={algo['k']} is not allowed: it must be below the {n_particles} particles "
                          "(num_trajectories * horizon) of an epoch.")
    if algo_name in ON_POLICY:
        for key, col in (("kl_threshold", "kl_threshold"), ("lr_policy", "lr_policy"), ("lr_safety", "lr_safety"),
                         ("policy_hidden", "policy_hidden"), ("value_hidden", "value_hidden")):
            if algo.get(key) is None:
                algo[key] = table[col]
        require_number(plain, "algo.kl_threshold", low=0.0, low_open=True)
        require_number(plain, "algo.lr_policy", low=0.0, low_open=True)
        require_number(plain, "algo.lr_safety", low=0.0)
        require_number(plain, "algo.max_inner_steps", low=1, integer=True)
        require_number(plain, "algo.max_backtracks", low=0, integer=True)
        require_number(plain, "algo.value_steps", low=0, integer=True)
        require_number(plain, "algo.value_batch_size", low=1, integer=True)
        require_number(plain, "algo.value_lr", low=0.0, low_open=True)
        require_number(plain, "algo.gamma", low=0.0, high=1.0, low_open=True)
        require_bool(plain, "algo.normalize_inputs")
        require_bool(plain, "algo.normalize_particles")
        require_choice(plain, "algo.trust_region", KNNTrustRegion.SEMANTICS)
        require_choice(plain, "algo.episode_cost_per", ("trajectory", "episode"))
        if algo_name == "cem":
            require_choice(plain, "algo.cost_units", CEMLoss.COST_UNITS)
            require_choice(plain, "algo.cost_estimate", CEMLoss.COST_ESTIMATES)
            require_choice(plain, "algo.advantage", ("gae", "td0", "td1", "td_lambda"))
            require_choice(plain, "algo.value_activation", ("relu", "tanh", "elu"))
            require_choice(plain, "algo.multiplier", CEMLoss.MULTIPLIERS)
            require_number(plain, "algo.pid_kp", low=0.0)
            require_number(plain, "algo.pid_kd", low=0.0)
        require_number(plain, "algo.lmbda", low=0.0, high=1.0)
        require_number(plain, "algo.eps", low=0.0, low_open=True)
        require_number(plain, "algo.log_std_init")
        require_number(plain, "algo.init_safety_weight", low=0.0)
        require_int_list(plain, "algo.policy_hidden")
        require_int_list(plain, "algo.value_hidden")
        require_bool(plain, "algo.squash_actions", allow_none=True)
    else:
        require_number(plain, "alpha", low=0.0, high=1.0, low_open=True)
        require_number(plain, "algo.eval_every_epochs", low=1, integer=True)
        validate_sac_algo(plain)
        validate_critic(plain)
        validate_network(plain)
        if algo_name == "sac_lag_ir":
            k = require_number(plain, "algo.intrinsic_k", low=1, integer=True)
            if require_choice(plain, "algo.intrinsic_source", ("window", "batch")) == "batch":
                batch = plain["schedule"]["batch_size"]
                if isinstance(batch, int) and k >= batch:
                    raise ConfigError(f"algo.intrinsic_k={k} is not allowed with algo.intrinsic_source=batch and "
                                      f"schedule.batch_size={batch}: the neighbour is the k-th nearest of the batch's "
                                      f"other {batch - 1} rows; use intrinsic_k < batch_size.")
            require_number(plain, "algo.intrinsic_window", low=1, integer=True)
            require_number(plain, "algo.intrinsic_scale", low=0.0)
        if plain.get("total_frames") is None:
            plain["total_frames"] = plain["epochs"] * plain["horizon"]
        sched = plain["schedule"]
        sched["log_every"] = plain["horizon"]
        sched["eval_every"] = algo["eval_every_epochs"] * plain["horizon"]
        validate_schedule(plain)
    reject_nonfinite(plain)  # the settings not checked by name above
    return plain
