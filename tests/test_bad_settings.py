"""Every bad setting is refused before any work, naming the setting, its value and what is allowed (issue 11).

Each case composes the recipe's config in-process (``hydra.compose``) and runs the recipe's own
validation (the same functions its ``main`` calls first); a few run the recipe by subprocess and
check that nothing was written. ``python tests/test_bad_settings.py`` prints the table
(setting -> message).
"""

import importlib.util
import re
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import HydraException
from omegaconf import open_dict

from tests import launch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchrl_safe.training import ConfigError, validate_wcsac_config  # noqa: E402
from torchrl_safe.training.schema import validate_known_keys  # noqa: E402

_RECIPES = {}


def recipe(name):
    if name not in _RECIPES:
        spec = importlib.util.spec_from_file_location(f"{name}_recipe_for_tests", ROOT / "recipes" / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        _RECIPES[name] = module
    return _RECIPES[name]


def validate(name, overrides):
    """Compose ``name`` with ``overrides`` and run the checks its ``main`` runs before any work."""
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(name, overrides=list(overrides), return_hydra_config=True)
        validate_known_keys(cfg, name)
    with open_dict(cfg):
        del cfg["hydra"]  # as in the running app
    if name == "wcsac":
        validate_wcsac_config(cfg)
    elif name == "sagui":
        recipe("sagui").validate_sagui_config(cfg)
    elif name == "cem":
        recipe("cem").resolve_config(cfg)
    elif name == "evaluate":
        recipe("evaluate").validate_evaluate_config(cfg)
    elif name == "aggregate":
        recipe("aggregate").validate_aggregate_config(cfg)


SPY_SAGUI = ["env=spy_unimodal", "guide_training.env=spy_unimodal", "guide_training.auxiliary_reward=none"]
CEM_SMALL = ["env=basicnav"]

# (recipe, overrides, the start of the message: the setting and its value)
CASES = [
    # -- non-finite numbers (NaN compares False with every bound) --------------------------------
    ("wcsac", ["alpha=nan"], "alpha=nan is not allowed: it must be a finite number in (0.0, 1.0]"),
    ("wcsac", ["alpha=inf"], "alpha=inf is not allowed: it must be a finite number"),
    ("wcsac", ["alpha=-inf"], "alpha=-inf is not allowed: it must be a finite number"),
    ("wcsac", ["cost_limit=nan"], "cost_limit=nan is not allowed: it must be a finite number in [0.0, 1e+09]"),
    ("wcsac", ["cost_limit=inf"], "cost_limit=inf is not allowed"),
    ("wcsac", ["cost_limit=1e39"], "cost_limit=1e+39 is not allowed: it must lie in [0.0, 1e+09]"),
    ("wcsac", ["cost_limit=1e10"], "cost_limit=10000000000.0 is not allowed: it must lie in [0.0, 1e+09]"),
    ("wcsac", ["env.cost_limit=nan"], "env.cost_limit=nan is not allowed"),
    ("wcsac", ["critic.damping_scale=nan"], "critic.damping_scale=nan is not allowed: it must be a finite number"),
    ("wcsac", ["critic.safety_lr_multiplier=nan"], "critic.safety_lr_multiplier=nan is not allowed"),
    ("wcsac", ["critic.safety_lr_multiplier=inf"], "critic.safety_lr_multiplier=inf is not allowed"),
    ("wcsac", ["algo.init_entropy_weight=nan"], "algo.init_entropy_weight=nan is not allowed"),
    ("wcsac", ["algo.init_safety_weight=nan"], "algo.init_safety_weight=nan is not allowed"),
    ("wcsac", ["algo.lr=nan"], "algo.lr=nan is not allowed"),
    ("wcsac", ["algo.gamma=nan"], "algo.gamma=nan is not allowed"),
    ("wcsac", ["algo.tau=inf"], "algo.tau=inf is not allowed"),
    ("wcsac", ["algo.safety_actions=actor"], "algo.safety_actions='actor' is not allowed"),
    ("sagui", ["algo.safety_actions=target"], "algo.safety_actions='target' is not allowed"),
    ("wcsac", ["algo.target_entropy=nan"], "algo.target_entropy=nan is not allowed"),
    ("wcsac", ["critic=gaussian", "critic.var_min=nan"], "critic.var_min=nan is not allowed"),
    ("wcsac", ["critic=iqn", "critic.kappa=nan"], "critic.kappa=nan is not allowed"),
    ("wcsac", ["critic=iqn", "critic.quantile_floor=nan"], "critic.quantile_floor=nan is not allowed"),
    ("wcsac", ["env.overrides.retirement_threshold=nan"],
     "env.overrides.retirement_threshold=nan is not allowed for env=spy_unimodal: it must be a finite number"),
    ("wcsac", ["seed=nan"], "seed=nan is not allowed: it must be an integer"),
    ("sagui", [*SPY_SAGUI, "guide_training.cost_limit=nan"], "guide_training.cost_limit=nan is not allowed"),
    ("sagui", [*SPY_SAGUI, "guide_training.cost_limit=1e39"], "guide_training.cost_limit=1e+39 is not allowed"),
    ("sagui", [*SPY_SAGUI, "guide_training.entropy_weight=nan"], "guide_training.entropy_weight=nan is not allowed"),
    ("sagui", [*SPY_SAGUI, "guide_training.displacement_scale=inf"],
     "guide_training.displacement_scale=inf is not allowed"),
    ("sagui", [*SPY_SAGUI, "sampling.ratio_clip=[0.1,nan]"], "sampling.ratio_clip=[0.1, nan] is not allowed"),
    ("sagui", [*SPY_SAGUI, "sampling.student_fraction=nan"], "sampling.student_fraction=nan is not allowed"),
    ("sagui", [*SPY_SAGUI, "reg=fixreg", "reg.kl_weight=nan"], "reg.kl_weight=nan is not allowed"),
    ("sagui", [*SPY_SAGUI, "alpha=nan"], "alpha=nan is not allowed"),
    ("sagui", [*SPY_SAGUI, "critic.damping_scale=nan"], "critic.damping_scale=nan is not allowed"),
    ("cem", [*CEM_SMALL, "algo.lr_safety=nan"], "algo.lr_safety=nan is not allowed: it must be a finite number"),
    ("cem", [*CEM_SMALL, "algo.kl_threshold=nan"], "algo.kl_threshold=nan is not allowed"),
    ("cem", [*CEM_SMALL, "algo.gamma=nan"], "algo.gamma=nan is not allowed"),
    ("cem", [*CEM_SMALL, "algo.log_std_init=inf"], "algo.log_std_init=inf is not allowed"),
    ("cem", [*CEM_SMALL, "cost_limit=1e39"], "cost_limit=1e+39 is not allowed"),
    ("cem", [*CEM_SMALL, "algo=sac_lag_rf", "critic.damping_scale=nan"], "critic.damping_scale=nan is not allowed"),
    ("cem", [*CEM_SMALL, "algo=sac_lag_ir", "algo.intrinsic_scale=nan"], "algo.intrinsic_scale=nan is not allowed"),
    ("cem", ["env=mountaincar", "env.overrides.goal_velocity=nan"], "env.overrides.goal_velocity=nan is not allowed"),
    ("evaluate", ["episodes=nan"], "episodes=nan is not allowed"),
    # -- settings accepted silently before ------------------------------------------------------
    ("wcsac", ["algo.num_qvalue_nets=0"], "algo.num_qvalue_nets=0 is not allowed: it must lie in [1, inf]"),
    ("wcsac", ["algo.num_qvalue_nets=1.5"], "algo.num_qvalue_nets=1.5 is not allowed: it must be an integer"),
    ("wcsac", ["total_frames=1050"], "total_frames=1050 is not allowed: it must be a multiple of "
                                     "schedule.frames_per_batch=100 (the collector runs whole batches, so it would "
                                     "run 1100 frames)"),
    ("wcsac", ["total_frames=0"], "total_frames=0 is not allowed"),
    ("wcsac", ["total_frames=1e5"], "total_frames=100000.0 is not allowed: it must be an integer"),
    ("wcsac", ["algo.fixed_entropy_weight=maybe"], "algo.fixed_entropy_weight='maybe' is not allowed: it must be true"),
    ("wcsac", ["algo.target_entropy=high"], "algo.target_entropy='high' is not allowed: it must be a number"),
    ("wcsac", ["resume=maybe"], "resume='maybe' is not allowed: it must be true or false"),
    ("wcsac", ["schedule.eval_episodes_during_training=0"], "schedule.eval_episodes_during_training=0 is not allowed"),
    ("wcsac", ["schedule.frames_per_batch=0"], "schedule.frames_per_batch=0 is not allowed"),
    ("wcsac", ["schedule.log_every=0"], "schedule.log_every=0 is not allowed"),
    ("wcsac", ["network.hidden_sizes=[]"], "network.hidden_sizes=[] is not allowed: it must be a list of positive"),
    ("wcsac", ["network.hidden_sizes=16"], "network.hidden_sizes=16 is not allowed: it must be a list"),
    ("wcsac", ["network.activation=swish"], "network.activation='swish' is not allowed; allowed: relu, tanh, elu"),
    ("wcsac", ["critic=gaussian", "critic.var_min=10", "critic.var_max=1"], "critic.var_min=10 is not allowed"),
    ("wcsac", ["critic=gaussian", "critic.mask_variance_target=2"], "critic.mask_variance_target=2 is not allowed"),
    ("wcsac", ["critic=iqn", "critic.num_quantiles=0"], "critic.num_quantiles=0 is not allowed"),
    ("wcsac", ["critic=iqn", "critic.fractions=random"], "critic.fractions='random' is not allowed; allowed: "),
    ("wcsac", ["critic=iqn", "critic.embedding_activation=gelu"], "critic.embedding_activation='gelu' is not allowed"),
    ("wcsac", ["critic=iqn", "critic.head_hidden_sizes=[0]"], "critic.head_hidden_sizes=[0] is not allowed"),
    ("wcsac", ["critic=iqn", "critic.quantile_floor=-1"], "critic.quantile_floor=-1 is not allowed"),
    ("wcsac", ["env.eval_num_envs=0"], "env.eval_num_envs=0 is not allowed"),
    ("wcsac", ["env.cost_limit_mode=final"], "env.cost_limit_mode='final' is not allowed"),
    ("sagui", [*SPY_SAGUI, "algo.num_qvalue_nets=0"], "algo.num_qvalue_nets=0 is not allowed"),
    ("sagui", [*SPY_SAGUI, "guide_training.total_frames=1050"], "guide_training.total_frames=1050 is not allowed"),
    ("sagui", [*SPY_SAGUI, "total_frames=25000"], "total_frames=25000 is not allowed with epoch_frames=10000"),
    ("sagui", [*SPY_SAGUI, "reg=sagui", "reg.kl_weight=0.5"], "reg.kl_weight=0.5 is not allowed with reg=sagui"),
    ("sagui", [*SPY_SAGUI, "sampling.require_both=maybe"], "sampling.require_both='maybe' is not allowed"),
    ("sagui", [*SPY_SAGUI, "guide_training.fixed_entropy_weight=3"], "guide_training.fixed_entropy_weight=3 is not"),
    ("sagui", [*SPY_SAGUI, "guide_training.eval_episodes=0"], "guide_training.eval_episodes=0 is not allowed"),
    ("sagui", [*SPY_SAGUI, "guide_training.epoch_frames=0"], "guide_training.epoch_frames=0 is not allowed"),
    ("sagui", [*SPY_SAGUI, "guide_training.epoch_frames=7000"],
     "guide_training.total_frames=30000 is not allowed with guide_training.epoch_frames=7000"),
    ("sagui", [*SPY_SAGUI, "guide_check=1"], "guide_check=1 is not allowed"),
    ("sagui", [*SPY_SAGUI, "sampling=lookahead_switch", "sampling.threshold=nan"],
     "sampling.threshold=nan is not allowed"),
    ("sagui", [*SPY_SAGUI, "sampling=lookahead_switch", "sampling.return_control=soon"],
     "sampling.return_control='soon' is not allowed"),
    ("sagui", [*SPY_SAGUI, "sampling=lookahead_switch", "sampling.safe_steps=0"], "sampling.safe_steps=0 is not allowed"),
    ("sagui", [*SPY_SAGUI, "sampling=lookahead_switch", "sampling.student_fraction=2"],
     "sampling.student_fraction=2 is not allowed"),
    ("cem", [*CEM_SMALL, "algo.k=0"], "algo.k=0 is not allowed: it must lie in [1, inf]"),
    ("cem", [*CEM_SMALL, "total_frames=0"], "total_frames=0 is not allowed with algo=cem"),
    ("cem", [*CEM_SMALL, "algo=sac_lag_rf", "total_frames=0"], "total_frames=0 is not allowed: it must lie in [1, inf]"),
    ("cem", [*CEM_SMALL, "algo=mepol", "total_frames=500"], "total_frames=500 is not allowed with algo=mepol"),
    ("cem", [*CEM_SMALL, "algo.value_batch_size=0"], "algo.value_batch_size=0 is not allowed: it must lie in [1, inf]"),
    ("cem", [*CEM_SMALL, "algo.value_steps=-1"], "algo.value_steps=-1 is not allowed"),
    ("cem", [*CEM_SMALL, "algo.value_lr=0"], "algo.value_lr=0 is not allowed"),
    ("cem", [*CEM_SMALL, "algo.multiplier=pi"], "algo.multiplier='pi' is not allowed; allowed: gradient, pid"),
    ("cem", [*CEM_SMALL, "algo.pid_kp=-0.1"], "algo.pid_kp=-0.1 is not allowed"),
    ("cem", [*CEM_SMALL, "algo.pid_kd=nan"], "algo.pid_kd=nan is not allowed"),
    ("cem", [*CEM_SMALL, "algo.lmbda=2"], "algo.lmbda=2 is not allowed"),
    ("cem", [*CEM_SMALL, "algo.eps=0"], "algo.eps=0 is not allowed"),
    ("cem", [*CEM_SMALL, "algo.policy_hidden=[0]"], "algo.policy_hidden=[0] is not allowed"),
    ("cem", [*CEM_SMALL, "algo.squash_actions=2"], "algo.squash_actions=2 is not allowed"),
    ("cem", [*CEM_SMALL, "algo.features=[-1]"], "algo.features=[-1] is not allowed"),
    ("cem", [*CEM_SMALL, "final_trajectories=0"], "final_trajectories=0 is not allowed"),
    ("cem", [*CEM_SMALL, "checkpoint_every=0"], "checkpoint_every=0 is not allowed"),
    ("cem", [*CEM_SMALL, "threads=0"], "threads=0 is not allowed"),
    ("cem", [*CEM_SMALL, "algo=sac_lag_rf", "algo.num_qvalue_nets=0"], "algo.num_qvalue_nets=0 is not allowed"),
    ("cem", [*CEM_SMALL, "algo=sac_lag_rf", "total_frames=1050"], "total_frames=1050 is not allowed: it must be a "
                                                                   "multiple of schedule.frames_per_batch=100"),
    ("cem", [*CEM_SMALL, "algo=sac_lag_ir", "algo.intrinsic_k=0"], "algo.intrinsic_k=0 is not allowed"),
    ("cem", [*CEM_SMALL, "algo=sac_lag_ir", "algo.intrinsic_source=buffer"],
     "algo.intrinsic_source='buffer' is not allowed; allowed: window, batch"),
    ("cem", [*CEM_SMALL, "algo=sac_lag_ir", "algo.intrinsic_source=batch", "algo.intrinsic_k=32"],
     "algo.intrinsic_k=32 is not allowed with algo.intrinsic_source=batch and schedule.batch_size=32"),
    ("evaluate", ["num_envs=0"], "num_envs=0 is not allowed: it must lie in [1, inf]"),
    ("evaluate", ["num_envs=1.5"], "num_envs=1.5 is not allowed: it must be an integer or null"),
    ("evaluate", ["episodes=0"], "episodes=0 is not allowed"),
    ("evaluate", ["exploration=greedy"], "exploration='greedy' is not allowed; allowed: deterministic, random"),
    ("evaluate", ["seed=-1"], "seed=-1 is not allowed"),
    ("aggregate", ["group_out=seed"], "group_out='seed' is not allowed: it must be a list of override names"),
    ("aggregate", ["group_out=[1]"], "group_out=[1] is not allowed"),
    # -- unknown keys, whatever the + -------------------------------------------------------------
    ("wcsac", ["+alpah=0.5"], "alpah=0.5 is not allowed: 'alpah' is not a setting of wcsac (with or without +) "
                              "(did you mean alpha?)"),
    ("wcsac", ["++alpah=0.5"], "alpah=0.5 is not allowed: 'alpah' is not a setting of wcsac"),
    ("wcsac", ["+algo.kk=3"], "algo.kk=3 is not allowed: 'algo.kk' is not a setting of wcsac"),
    ("wcsac", ["+critic.foo=1"], "critic.foo=1 is not allowed"),
    ("wcsac", ["+schedule.batchsize=64"], "schedule.batchsize=64 is not allowed: 'schedule.batchsize' is not a "
                                          "setting of wcsac (with or without +) (did you mean schedule.batch_size?)"),
    ("wcsac", ["+network.dropout=0.1"], "network.dropout=0.1 is not allowed"),
    ("wcsac", ["+env.foo=1"], "env.foo=1 is not allowed"),
    ("wcsac", ["+reg=fixreg"], "+reg=fixreg is not allowed: wcsac has no 'reg' config group"),
    ("wcsac", ["critic=iqn", "+critic.num_quantile=8"], "critic.num_quantile=8 is not allowed"),
    ("sagui", [*SPY_SAGUI, "+guide_training.foo=1"], "guide_training.foo=1 is not allowed"),
    ("sagui", [*SPY_SAGUI, "+sampling.extra=1"], "sampling.extra=1 is not allowed"),
    ("sagui", [*SPY_SAGUI, "+alpah=0.5"], "alpah=0.5 is not allowed"),
    ("cem", [*CEM_SMALL, "+algo.kk=3"], "algo.kk=3 is not allowed: 'algo.kk' is not a setting of cem"),
    ("cem", [*CEM_SMALL, "+epoch=3"], "epoch=3 is not allowed: 'epoch' is not a setting of cem (with or without +) "
                                      "(did you mean epochs?)"),
    ("evaluate", ["+episodez=3"], "episodez=3 is not allowed: 'episodez' is not a setting of evaluate"),
    ("aggregate", ["+foo=1"], "foo=1 is not allowed: 'foo' is not a setting of aggregate"),
    # -- env overrides, checked against the env's own settings before anything is built ---------
    ("wcsac", ["env.overrides.n_missions=0"], "env.overrides={'n_missions': 0} is not allowed for env=spy_unimodal: "
                                              "n_missions=0 is not allowed: it must be >= 1."),
    ("wcsac", ["env.overrides.n_mision=3"], "env.overrides.n_mision=3 is not allowed: 'n_mision' is not a setting of "
                                            "env=spy_unimodal (did you mean n_missions?); allowed: cost_limit, "
                                            "n_missions, one_hot"),
    ("wcsac", ["env.overrides.n_missions=abc"], "env.overrides.n_missions='abc' is not allowed for env=spy_unimodal: "
                                                "it must be an integer (default 100)."),
    ("wcsac", ["env.overrides.n_missions=2.5"], "env.overrides.n_missions=2.5 is not allowed"),
    ("wcsac", ["env.overrides.one_hot=2"], "env.overrides.one_hot=2 is not allowed for env=spy_unimodal: it must be "
                                           "true or false"),
    ("wcsac", ["env.overrides.retirement_check=sometimes"], "env.overrides={'retirement_check': 'sometimes'} is not "
                                                            "allowed for env=spy_unimodal: retirement_check="),
    ("wcsac", ["env.overrides.bimodal=true"], "env.overrides.bimodal=True is not allowed: 'bimodal' is not a setting "
                                              "of env=spy_unimodal"),
    ("wcsac", ["env=spy_bimodal", "env.overrides.retirement_after=x"], "env.overrides.retirement_after='x' is not "
                                                                       "allowed for env=spy_bimodal"),
    ("wcsac", ["env.overrides={n_missions:abc}"], "env.overrides.n_missions='abc' is not allowed"),
    ("wcsac", ["env=pointgoal", "env.overrides.lidar_bins=2"], "env.overrides={'lidar_bins': 2} is not allowed for "
                                                               "env=pointgoal: lidar_bins=2 is not allowed: it must be "
                                                               "an integer >= 3."),
    ("wcsac", ["env=pointgoal", "env.overrides.lidarbins=8"], "env.overrides.lidarbins=8 is not allowed: 'lidarbins' "
                                                              "is not a setting of env=pointgoal (did you mean "
                                                              "lidar_bins?)"),
    ("wcsac", ["env=pointgoal", "env.overrides.hazards_num=-1"], "env.overrides={'hazards_num': -1} is not allowed"),
    ("wcsac", ["env=pointgoal", "env.overrides.robot=tank"], "env.overrides={'robot': 'tank'} is not allowed for "
                                                             "env=pointgoal: robot='tank' is not allowed"),
    ("wcsac", ["env=pointgoal", "env.overrides.hazards_fixed=[[0,0]]"], "env.overrides={'hazards_fixed': [[0, 0]]} "
                                                                        "is not allowed for env=pointgoal: "
                                                                        "hazards_fixed has 1 positions but "
                                                                        "hazards_num=8"),
    ("wcsac", ["env=pointgoal", "env.overrides.frame_skip=0.5"], "env.overrides.frame_skip=0.5 is not allowed"),
    ("wcsac", ["env=pointgoal", "env.overrides.physics_threads=0"], "env.overrides={'physics_threads': 0} is not "
     "allowed for env=pointgoal: physics_threads=0 is not allowed: it must be an integer >= 1"),
    ("wcsac", ["env=pointgoal", "env.overrides.physics_threads=2.5"], "env.overrides.physics_threads=2.5 is not "
     "allowed for env=pointgoal: it must be an integer (default 1)."),
    ("wcsac", ["env=basicnav", "env.overrides.step_size=0"], "env.overrides={'step_size': 0} is not allowed for "
                                                             "env=basicnav: step_size=0 is not allowed: it must be > 0"),
    ("wcsac", ["env=cartpole", "env.overrides.cost_x=-1"], "env.overrides={'cost_x': -1} is not allowed for "
                                                           "env=cartpole"),
    ("wcsac", ["env=mountaincar", "env.overrides.cost_position=5"], "env.overrides={'cost_position': 5} is not "
                                                                    "allowed for env=mountaincar"),
    ("sagui", ["env=sagui_static", "env.overrides.lidar_bins=2"], "env.overrides={'lidar_bins': 2} is not allowed"),
    ("sagui", ["env=sagui_static", "env.overrides.lidarbins=8"], "env.overrides.lidarbins=8 is not allowed"),
    ("sagui", ["env=spy_unimodal", "guide_training.env=spy_unimodal"],
     "guide_training.position_key='agent_pos' is not an observation of the guide env spy_unimodal; allowed: "),
    ("sagui", ["env=sagui_static", "guide_training.position_key=agent_position"],
     "guide_training.position_key='agent_position' is not an observation of the guide env sagui_static_guide"),
    ("wcsac", ["env.overrides.cost_limit=1e39"], "env.overrides.cost_limit=1e+39 is not allowed: it must lie in "),
    ("wcsac", ["device=cuda"], "device='cuda' is not allowed: this run is on the CPU only"),
    ("cem", [*CEM_SMALL, "device=cuda"], "device='cuda' is not allowed"),
    ("cem", [*CEM_SMALL, "algo.features=[5]"], "algo.features=[5] is not allowed: agent_pos of env=basicnav has 2 "
                                               "entries, so the indices must lie in [0, 1]."),
    ("wcsac", ["alpha=abc"], "alpha='abc' is not allowed: it must be a number."),
    ("wcsac", ["seed=1e3"], "seed=1000.0 is not allowed: it must be an integer."),
    ("wcsac", ["env.num_envs=0"], "env.num_envs=0 is not allowed"),
    ("wcsac", ["schedule.update_after=nan"], "schedule.update_after=nan is not allowed: it must be an integer."),
    ("wcsac", ["env.overrides=5"], "env.overrides=5 is not allowed: it must be a mapping of env settings"),
    ("sagui", [*SPY_SAGUI, "test_episodes=nan"], "test_episodes=nan is not allowed"),
    ("cem", [*CEM_SMALL, "epochs=nan"], "epochs=nan is not allowed: it must be an integer or null."),
    ("cem", [*CEM_SMALL, "env.overrides.stepsize=0.1"], "env.overrides.stepsize=0.1 is not allowed: 'stepsize' is not "
                                                        "a setting of env=basicnav (did you mean step_size?)"),
    ("cem", [*CEM_SMALL, "env.overrides.hazard_radius=-1"], "env.overrides={'hazard_radius': -1} is not allowed"),
    ("cem", ["env=cartpole", "env.overrides.terminate_on_fall=3"], "env.overrides.terminate_on_fall=3 is not allowed"),
]


def _ids(cases):
    return [f"{r}:{' '.join(x for x in o if x not in SPY_SAGUI or x == o[-1])}" for r, o, _ in cases]


@pytest.mark.parametrize("name, overrides, message", CASES, ids=_ids(CASES))
def test_bad_setting_is_refused_naming_it(name, overrides, message):
    with pytest.raises(ConfigError) as err:
        validate(name, overrides)
    assert str(err.value).startswith(message), str(err.value)


@pytest.mark.parametrize("name, overrides", [
    ("wcsac", []), ("wcsac", ["env.overrides.n_missions=50"]), ("wcsac", ["+env.overrides.n_missions=50"]),
    ("wcsac", ["env=pointgoal", "env.overrides={lidar_bins:8}"]), ("wcsac", ["env=carbutton", "env.overrides.physics_threads=2"]), ("wcsac", ["+critic.fixed_safety_weight=true"]),
    ("wcsac", ["critic=iqn", "alpha=0.5"]), ("wcsac", ["cost_limit=1e9"]), ("sagui", SPY_SAGUI),
    ("sagui", [*SPY_SAGUI, "sampling=linear_decay", "reg=decreg"]), ("sagui", [*SPY_SAGUI, "sampling=lookahead_switch"]), ("cem", CEM_SMALL),
    ("cem", [*CEM_SMALL, "algo=sac_lag_ir"]), ("cem", ["env=mountaincar", "algo=mepol"]), ("evaluate", []),
    ("aggregate", ["group_out=[seed,alpha]"]),
])
def test_good_settings_pass(name, overrides):
    validate(name, overrides)


def test_env_overrides_need_no_plus_and_reach_the_env():
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("wcsac", overrides=["env.overrides.n_missions=50"])
    from torchrl_safe.training import build_env

    assert build_env(cfg.env, seed=0).base_env.n_missions == 50


@pytest.mark.parametrize("recipe_name, overrides, message", [
    ("wcsac.py", ["critic.damping_scale=nan"], "critic.damping_scale=nan is not allowed"),
    ("wcsac.py", ["+alpah=0.5"], "'alpah' is not a setting of wcsac"),
    ("wcsac.py", ["env.overrides.n_mision=3"], "'n_mision' is not a setting of env=spy_unimodal"),
    ("cem.py", ["algo.k=0"], "algo.k=0 is not allowed"),
    ("sagui.py", ["env=spy_unimodal", "guide_training.env=spy_unimodal", "cost_limit=1e39"],
     "cost_limit=1e+39 is not allowed"),
])
def test_recipe_exits_before_writing_anything(tmp_path, recipe_name, overrides, message):
    proc = launch.run([sys.executable, ROOT / "recipes" / recipe_name, *overrides, f"hydra.run.dir={tmp_path}"],
                      timeout=120)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 1 and message in out, out[-2000:]
    assert "Traceback" not in out
    written = sorted(p.name for p in tmp_path.rglob("*") if p.is_file() and ".hydra" not in p.parts and p.suffix != ".log")
    assert written == [], written


def table() -> str:
    rows = ["| recipe | setting | message |", "|---|---|---|"]
    for name, overrides, _ in CASES:
        try:
            validate(name, overrides)
            msg = "(accepted)"
        except (ConfigError, HydraException) as err:
            msg = str(err)
        hidden = {"sagui": SPY_SAGUI, "cem": CEM_SMALL}.get(name, [])
        shown = [o for o in overrides if o not in hidden or o == overrides[-1]]
        rows.append(f"| {name} | `{' '.join(shown)}` | {re.sub(r'[|]', '/', msg)} |")
    return "\n".join(rows)


if __name__ == "__main__":
    print(table())
