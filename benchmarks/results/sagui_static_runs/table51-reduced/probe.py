"""Probe: pi_b cost of the trained look-ahead student with the seed-0 guide for several thresholds / return rules."""
import importlib.util, time
from pathlib import Path
import torch
from hydra import compose, initialize_config_dir
from torchrl.envs.utils import ExplorationType
ROOT = Path("/work/wt-sagui")
spec = importlib.util.spec_from_file_location("r", ROOT / "recipes" / "sagui.py"); r = importlib.util.module_from_spec(spec); spec.loader.exec_module(r)
from torchrl_safe.modules import load_policy, load_critic
from torchrl_safe.collectors import GuideStudentPolicy, add_switch_state
from torchrl_safe.evaluation import run_episodes
from torchrl_safe.training import build_env
from torchrl_safe.transforms import SafetyMapping
with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
    cfg = compose("sagui", overrides=["env=sagui_static"])
base = ROOT / "outputs/benchmarks/sagui_static/table51-reduced"
guide, gspec = load_policy(base / "guides/seed0/guide/policy.pt")
critic, info = load_critic(base / "guides/seed0/guide/policy.pt")
print("guide d_bar", info)
for run in ("lookahead_switch", "control_switch"):
    student, _ = load_policy(base / f"runs/{run}/seed0/student/policy.pt")
    student.in_keys  # noqa
    def env():
        e = build_env(cfg.env, 7_000_001, 10, name="sagui_static")
        e.append_transform(SafetyMapping.for_env(e.base_env, gspec["observation_keys"]))
        return add_switch_state(e)
    alone = run_episodes(env(), student, 20, exploration=ExplorationType.RANDOM)
    print(run, "student alone: cost", float(alone.costs.mean()))
    for mode, thr, rc in [("control_switch", None, None), ("lookahead_switch", 0.5, "after_k"),
                          ("lookahead_switch", 0.5, "never"), ("lookahead_switch", 0.2, "after_k"),
                          ("lookahead_switch", 0.1, "after_k"), ("lookahead_switch", 0.05, "after_k")]:
        kw = {} if mode == "control_switch" else dict(guide_cost_critic=critic, threshold=thr, return_control=rc, safe_steps=10)
        torch.manual_seed(0)
        t = time.time()
        pol = GuideStudentPolicy(student, guide, mode=mode, **kw)
        eps = run_episodes(env(), pol, 20, exploration=ExplorationType.RANDOM)
        c = eps.costs.flatten()
        print(f"  {mode} thr={thr} return={rc}: pi_b cost mean {float(c.mean()):.2f}, episodes over d {int((c > 5).sum())}/{c.numel()} ({time.time()-t:.1f}s)", flush=True)
