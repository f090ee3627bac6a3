"""WCSAC-IQN (chapter 4) from plain torchrl building blocks plus torchrl-safe's loss, critic and env.

No library builder or trainer: torchrl's ``ProbabilisticActor`` + ``TanhNormal`` + ``MLP`` actor,
a ``ValueOperator`` reward critic, ``Collector``, ``TensorDictReplayBuffer`` over a
``LazyTensorStorage``, ``SoftUpdate`` and ``torch.optim.Adam``; from torchrl-safe only
``WCSACLoss`` (eq 3.13-3.14), ``QuantileCostLoss`` with its quantile network (eq 4.1-4.4), an env
and the ``EpisodeCost`` transform.

    python examples/wcsac_iqn_torchrl.py --frames 20000 --alpha 0.1       # the Spy game, about a minute per 10k
    python examples/wcsac_iqn_torchrl.py --env static --frames 5000

``main(argv)`` returns a summary (the last losses, the training episode cost, how far the cost
critic and its target moved), which is what the test checks after a few hundred frames.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import RewardSum, TransformedEnv
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SoftUpdate

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from torchrl_safe import discounted_cost_limit  # noqa: E402
from torchrl_safe.envs import make_env  # noqa: E402
from torchrl_safe.modules import build_quantile_cost_critic  # noqa: E402
from torchrl_safe.objectives import QuantileCostLoss, WCSACLoss  # noqa: E402
from torchrl_safe.transforms import EpisodeCost  # noqa: E402


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", default="spy_bimodal", help="a torchrl_safe.envs name (spy_bimodal, static, ...)")
    p.add_argument("--frames", type=int, default=20_000, help="total environment steps")
    p.add_argument("--num-envs", type=int, default=4)
    p.add_argument("--frames-per-batch", type=int, default=200)
    p.add_argument("--init-random-frames", type=int, default=1_000)
    p.add_argument("--updates-per-batch", type=int, default=50)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--buffer-size", type=int, default=100_000)
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument("--alpha", type=float, default=0.1, help="risk level of the cost-CVaR constraint")
    p.add_argument("--cost-limit", type=float, default=None, help="episode cost limit d (default: the env's)")
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--tau", type=float, default=0.005)
    p.add_argument("--seed", type=int, default=0)
    return p.parse_args(argv)


def make_actor(env, hidden) -> ProbabilisticActor:
    spec = env.full_action_spec[env.action_key]
    obs_dim, act_dim = env.observation_spec["observation"].shape[-1], spec.shape[-1]
    net = torch.nn.Sequential(MLP(in_features=obs_dim, out_features=2 * act_dim, num_cells=hidden),
                              NormalParamExtractor())
    return ProbabilisticActor(
        TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low[0], "high": spec.space.high[0]},
        return_log_prob=True,
    )


def main(argv=None) -> dict:
    args = parse_args(argv)
    torch.manual_seed(args.seed)

    # env: a native batched torchrl-safe env; EpisodeCost is RewardSum's cost counterpart
    def make(seed):
        base = make_env(args.env, batch_size=args.num_envs, seed=seed)
        return TransformedEnv(base, EpisodeCost()).append_transform(RewardSum())

    env = make(args.seed)
    base = env.base_env
    obs_dim = env.observation_spec["observation"].shape[-1]
    act_dim = env.full_action_spec[env.action_key].shape[-1]
    n_constraints = env.observation_spec["cost"].shape[-1]
    d = base.cost_limit if args.cost_limit is None else args.cost_limit

    # networks: torchrl actor and reward critic, torchrl-safe's implicit quantile cost network
    actor = make_actor(env, args.hidden)
    qvalue = ValueOperator(MLP(in_features=obs_dim + act_dim, out_features=1, num_cells=args.hidden),
                           in_keys=["observation", "action"])
    quantiles = build_quantile_cost_critic(obs_dim, act_dim, args.hidden, num_constraints=n_constraints)
    loss = WCSACLoss(
        actor, qvalue, QuantileCostLoss(quantiles, gamma=args.gamma),
        cost_limit=discounted_cost_limit(d, args.gamma, base.max_episode_steps),  # d̄, section 2.2
        alpha=args.alpha, gamma=args.gamma,
    )
    optimizer = torch.optim.Adam(loss.param_groups(args.lr), lr=args.lr)  # ω gets its own lr multiplier
    target_updater = SoftUpdate(loss, tau=args.tau)  # every target_*_params, the cost critic's included
    replay = TensorDictReplayBuffer(storage=LazyTensorStorage(args.buffer_size), batch_size=args.batch_size)
    # auto_register_policy_transforms=False: the actor is not recurrent and needs no InitTracker (torchrl 0.15
    # warns about any module policy that 0.16 will append one)
    collector = Collector(make(args.seed + 1), actor, frames_per_batch=args.frames_per_batch,
                          total_frames=args.frames, init_random_frames=args.init_random_frames,
                          auto_register_policy_transforms=False)

    cost_params = {k: v.detach().clone() for k, v in loss.named_parameters() if k.startswith("cost_critic")}
    target_before = {k: v.detach().clone() for k, v in loss.named_buffers() if "target_" in k and "cost" in k}
    if not cost_params or not target_before:
        raise RuntimeError("found no cost-critic parameters or target parameters in the loss to follow")
    frames, last, episode_costs = 0, {}, []
    for batch in collector:
        frames += batch.numel()
        replay.extend(batch.reshape(-1))
        done = batch["next", "done"].reshape(-1)
        episode_costs += batch["next", "episode_cost"].reshape(done.shape[0], -1).sum(-1)[done].tolist()
        if frames < args.init_random_frames:
            continue
        for _ in range(args.updates_per_batch):
            losses = loss(replay.sample())
            total = sum(v for k, v in losses.items() if k.startswith("loss"))
            optimizer.zero_grad()
            total.backward()
            optimizer.step()
            target_updater.step()
        last = {k: float(v.detach().mean()) for k, v in losses.items()}
        recent = episode_costs[-20:]
        print(f"{frames:>7} frames  loss_qvalue={last['loss_qvalue']:.3f} loss_cost={last['loss_cost']:.3f} "
              f"ω={last['safety_weight']:.3f} episode cost={sum(recent) / max(1, len(recent)):.2f}", flush=True)
    collector.shutdown()

    def moved(before, now):
        return max((now[k] - v).abs().max().item() for k, v in before.items())

    summary = {
        "frames": frames,
        "losses": last,
        "losses_finite": bool(last) and all(math.isfinite(v) for v in last.values()),
        "episodes": len(episode_costs),
        "episode_cost": sum(episode_costs) / max(1, len(episode_costs)),
        "cost_critic_moved": moved(cost_params, dict(loss.named_parameters())),
        "cost_target_moved": moved(target_before, dict(loss.named_buffers())),
        "cost_limit": d,
    }
    print(summary)
    return summary


if __name__ == "__main__":
    main()
