r"""Gradient updates per second of SAC-Lag, WCSAC-GS and WCSAC-IQN against hand-written PyTorch twins.

Setup (issue 3): batch 256, 2×256 ReLU networks, observation 60, action 2. Each of our
updates is ``WCSACLoss`` forward + one backward of the summed losses + one step of the
recipes' optimizer (``build_optimizer``: fused Adam over ``loss.param_groups``) + their target
updater (``build_target_updater``). Its twin (:class:`HandwrittenWCSAC`) computes the same
losses with plain tensors and lists of weights (separate twin critics, one backward, the same
fused Adam groups, ``torch._foreach_lerp_`` for Polyak averaging).

Each repeat times every configuration's two implementations back to back, in a shuffled order,
and the table shows the median of these paired ours/twin ratios (with their quartiles) and the median
rates. By default the clock is this process's CPU time (``--clock cpu``), which other processes on a
shared machine disturb far less than wall time. Targets: ours / twin >= 0.9 for each algorithm; the IQN step at most
1.3x the GS step. WCSAC-IQN is the recipes' critic (one fraction draw per update); IQN-per-row
draws fresh fractions for every batch row, as the published code does.

    PYTHONPATH=. python benchmarks/update_speed.py [--repeats 7] [--updates 40]

``--runs S`` (issue 16) measures something else: updates per second *per run* of ``S`` runs trained as
one :class:`~torchrl_safe.objectives.VectorizedWCSAC` group (stacked parameters, one batched update,
including the ``torch.stack`` of the S sampled batches) against ``S`` sequential single runs (``OursWCSAC``,
the recipes' loss + fused Adam + target updater), interleaved, at the Spy (1-d obs/action, 2x16, batch
256, IQN), SaGui-Static (44-d obs, 2 actions, 2x32, batch 32, SAC-Lag) and 2x256 (60-d obs, batch 256,
SAC-Lag and IQN) settings; targets (S = 5, one thread): >= 2x, >= 3x, >= 0.95x::

    PYTHONPATH=. python benchmarks/update_speed.py --runs 5 --threads 1 [--repeats 7] [--updates 40]

Measured with torch's default thread count unless ``--threads`` is given; the machine may be
shared, so read the ratios (measured side by side) rather than the absolute rates. On a
loaded 2-core machine two intra-op threads make every timing erratic (one-off stalls of 10x);
``--threads 1`` gives repeatable ratios there.
"""

from __future__ import annotations

import argparse
import math
import random
import statistics
import time

import torch
from tensordict import TensorDict
from torch import nn
from torch.nn import functional as F

from torchrl_safe.modules import build_state_action_critic, build_tanh_normal_actor
from torchrl_safe.objectives import WCSACLoss, make_cost_critic
from torchrl_safe.training import build_optimizer, build_target_updater, keep_freed_memory

LOG2 = math.log(2.0)
HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


# ----------------------------------------------------------------------------------------
# The hand-written twin
# ----------------------------------------------------------------------------------------
def _mlp_params(sizes):
    params = []
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
        layer = nn.Linear(fan_in, fan_out)
        params += [nn.Parameter(layer.weight.detach().clone()), nn.Parameter(layer.bias.detach().clone())]
    return params


def _mlp(x, params, activate_last: bool = False):
    n = len(params) // 2
    for i in range(n):
        x = F.linear(x, params[2 * i], params[2 * i + 1])
        if i < n - 1 or activate_last:
            x = F.relu(x)
    return x


def _detached(params):
    return [p.detach() for p in params]


class HandwrittenWCSAC:
    """The WCSAC maths with plain tensors: ``critic`` is ``"expected"``, ``"gaussian"`` or ``"iqn"``.

    Parameters are lists of leaf tensors; :meth:`load_from` copies them from a ``WCSACLoss``
    so that both compute the same numbers (used by the tests).
    """

    def __init__(self, critic, obs_dim, act_dim, hidden=(256, 256), cost_limit=0.5, alpha=1.0, gamma=0.99,
                 damping=10.0, lr=1e-3, safety_lr_multiplier=1.0, tau=0.005, num_quantiles=20,
                 num_target_quantiles=20, num_cvar_quantiles=20, kappa=1.0, embedding_dim=64,
                 share_fractions=False):
        h = list(hidden)
        self.share = bool(share_fractions)
        self.critic, self.alpha, self.gamma, self.damping, self.tau = critic, alpha, gamma, damping, tau
        self.cost_limit = cost_limit
        self.N, self.Np, self.K, self.kappa, self.emb = num_quantiles, num_target_quantiles, num_cvar_quantiles, kappa, embedding_dim
        self.actor = _mlp_params([obs_dim, *h, 2 * act_dim])
        self.q = [_mlp_params([obs_dim + act_dim, *h, 1]) for _ in range(2)]
        if critic == "expected":
            self.c = [_mlp_params([obs_dim + act_dim, *h, 1])]
        elif critic == "gaussian":
            self.c = [_mlp_params([obs_dim + act_dim, *h, 1]), _mlp_params([obs_dim + act_dim, *h, 1])]
        else:
            self.c = [_mlp_params([obs_dim + act_dim, *h]), _mlp_params([embedding_dim, h[-1]]), _mlp_params([h[-1], 1])]
        self.q_t = [[p.detach().clone() for p in net] for net in self.q]
        self.c_t = [[p.detach().clone() for p in net] for net in self.c]
        self.raw_beta = nn.Parameter(torch.zeros(()))
        self.raw_omega = nn.Parameter(torch.zeros(1))
        self.target_entropy = -float(act_dim)
        main = self.actor + [p for n in self.q for p in n] + [p for n in self.c for p in n] + [self.raw_beta]
        self.optim = torch.optim.Adam([{"params": main, "lr": lr}, {"params": [self.raw_omega], "lr": lr * safety_lr_multiplier}],
                                      fused=True)
        self._online = [p for n in self.q + self.c for p in n]
        self._target = [p for n in self.q_t + self.c_t for p in n]
        self._freqs = math.pi * torch.arange(1, embedding_dim + 1, dtype=torch.float32)

    def load_from(self, loss: WCSACLoss):
        """Copy every parameter of ``loss`` (same architecture) into this twin."""
        def flat(td):
            return [t.detach() for t in td.values(True, True)]
        with torch.no_grad():
            for dst, src in zip(self.actor, flat(loss.actor_network_params)):
                dst.copy_(src)
            for i in range(2):
                for dst, src in zip(self.q[i], flat(loss.qvalue_network_params)):
                    dst.copy_(src[i])
                for dst, src in zip(self.q_t[i], flat(loss.target_qvalue_network_params)):
                    dst.copy_(src[i])
            src_c = flat(loss.cost_critic.cost_network_params)
            src_ct = flat(loss.cost_critic.target_cost_network_params)
            for dst, src in zip([p for n in self.c for p in n], src_c):
                dst.copy_(src)
            for dst, src in zip([p for n in self.c_t for p in n], src_ct):
                dst.copy_(src)
            self.raw_beta.copy_(loss.raw_entropy_weight)
            self.raw_omega.copy_(loss.raw_safety_weight)

    # -- pieces -------------------------------------------------------------------------
    def _sample(self, obs, params):
        loc, log_std = _mlp(obs, params).chunk(2, -1)
        scale = log_std.clamp(-20.0, 2.0).exp()
        eps = torch.randn_like(loc)
        u = loc + scale * eps
        log_prob = (-0.5 * eps.pow(2) - scale.log() - HALF_LOG_2PI - 2.0 * (LOG2 - u - F.softplus(-2.0 * u))).sum(-1, keepdim=True)
        return torch.tanh(u), log_prob  # bounds [-1, 1]

    def _quantiles(self, params, feats, tau):
        psi = F.relu(F.linear(torch.cos(tau.unsqueeze(-1) * self._freqs), params[1][0], params[1][1]))
        return F.linear(feats.unsqueeze(-2) * psi, params[2][0], params[2][1])

    def _cost_risk(self, sa, params, feats=None):
        """Gamma at (s, a) = ``sa``, and the intermediate values needed by the critic loss."""
        if self.critic == "expected":
            q = _mlp(sa, params[0])
            return q, q
        if self.critic == "gaussian":
            m = _mlp(sa, params[0])
            v = F.softplus(_mlp(sa, params[1])).clamp(1e-8, 1e8)
            if self.alpha == 1.0:
                return m, (m, v)
            z = math.sqrt(2.0) * torch.special.erfinv(torch.tensor(2.0 * self.alpha - 1.0, dtype=torch.float64)).item()
            coef = math.exp(-0.5 * z * z) / math.sqrt(2 * math.pi) / self.alpha
            return m + coef * v.clamp_min(1e-12).sqrt(), (m, v)
        raise ValueError(self.critic)

    def update(self, td):
        obs, act = td["observation"], td["action"]
        nobs, rew, cost = td["next", "observation"], td["next", "reward"], td["next", "cost"]
        nd = (~td["next", "terminated"]).float()
        beta = F.softplus(self.raw_beta).detach()
        omega = F.softplus(self.raw_omega).detach()
        g = self.gamma
        with torch.no_grad():
            na, nlp = self._sample(nobs, self.actor)
            nsa = torch.cat([nobs, na], -1)
            nq = torch.min(_mlp(nsa, self.q_t[0]), _mlp(nsa, self.q_t[1]))
            y = rew + g * nd * (nq - beta * nlp)
        sa = torch.cat([obs, act], -1)
        loss_q = 0.5 * (_mlp(sa, self.q[0]) - y).pow(2).mean() + 0.5 * (_mlp(sa, self.q[1]) - y).pow(2).mean()
        a_pi, lp = self._sample(obs, self.actor)
        sa_pi = torch.cat([obs, a_pi], -1)
        cd = [_detached(n) for n in self.c]
        if self.critic == "expected":
            qc = _mlp(sa, self.c[0])
            with torch.no_grad():
                yc = cost + g * nd * _mlp(nsa, self.c_t[0])
            loss_c = 0.5 * (qc - yc).pow(2).mean()
            risk_buf = qc.detach()
        elif self.critic == "gaussian":
            qc = _mlp(sa, self.c[0])
            vc = F.softplus(_mlp(sa, self.c[1])).clamp(1e-8, 1e8)
            with torch.no_grad():
                nm = _mlp(nsa, self.c_t[0])
                nv = F.softplus(_mlp(nsa, self.c_t[1])).clamp(1e-8, 1e8)
                ym = cost + g * nd * nm
                yv = (cost.pow(2) + nd * (2 * g * cost * nm + g * g * (nv + nm.pow(2))) - qc.detach().pow(2)).clamp(1e-8, 1e8)
            loss_c = 0.5 * (qc - ym).pow(2).mean() + 0.5 * (vc + yv - 2.0 * (vc * yv).sqrt()).mean()
            if self.alpha == 1.0:
                risk_buf = qc.detach()
            else:
                z = math.sqrt(2.0) * torch.special.erfinv(torch.tensor(2.0 * self.alpha - 1.0, dtype=torch.float64)).item()
                coef = math.exp(-0.5 * z * z) / math.sqrt(2 * math.pi) / self.alpha
                risk_buf = (qc + coef * vc.clamp_min(1e-12).sqrt()).detach()
        else:
            feats = _mlp(sa, self.c[0], activate_last=True)
            B = 1 if self.share else obs.shape[0]
            tau = torch.rand(B, self.N)
            tau_n = torch.rand(B, self.Np)
            z = self._quantiles(self.c, feats, tau)
            with torch.no_grad():
                zt = self._quantiles(self.c_t, _mlp(nsa, self.c_t[0], activate_last=True), tau_n)
                T = cost.unsqueeze(-2) + g * nd.unsqueeze(-2) * zt
            rho = T.unsqueeze(-3) - z.unsqueeze(-2)
            a = rho.abs()
            hub = torch.where(a <= self.kappa, 0.5 * rho.pow(2), self.kappa * (a - 0.5 * self.kappa)) / self.kappa
            w = (tau.unsqueeze(-1).unsqueeze(-1) - (rho.detach() < 0).float()).abs()
            loss_c = (w * hub).mean(-2).sum(-2).sum(-1).mean()
            tail = (1.0 - self.alpha) + self.alpha * torch.rand(B, self.K)
            with torch.no_grad():
                psi = F.relu(F.linear(torch.cos(tail.unsqueeze(-1) * self._freqs), cd[1][0], cd[1][1]))
                risk_buf = F.linear(feats.detach().unsqueeze(-2) * psi, cd[2][0], cd[2][1]).mean(-2)
            feats_pi = _mlp(sa_pi, cd[0], activate_last=True)
            risk_pi = F.linear(feats_pi.unsqueeze(-2) * psi, cd[2][0], cd[2][1]).mean(-2)
        if self.critic != "iqn":
            risk_pi, _ = self._cost_risk(sa_pi, cd)
        q_pi = torch.min(_mlp(sa_pi, _detached(self.q[0])), _mlp(sa_pi, _detached(self.q[1])))
        slack = self.cost_limit - risk_buf.mean(0)
        loss_pi = (beta * lp - q_pi + ((omega - self.damping * slack) * risk_pi).sum(-1, keepdim=True)).mean()
        loss_beta = -(F.softplus(self.raw_beta) * (lp.detach() + self.target_entropy)).mean()
        loss_omega = (F.softplus(self.raw_omega) * slack).sum()
        total = loss_pi + loss_q + loss_c + loss_beta + loss_omega
        self.optim.zero_grad(set_to_none=True)
        total.backward()
        self.optim.step()
        with torch.no_grad():
            torch._foreach_lerp_(self._target, self._online, self.tau)
        return {"loss_actor": loss_pi, "loss_qvalue": loss_q, "loss_cost": loss_c, "loss_entropy": loss_beta, "loss_safety": loss_omega}


# ----------------------------------------------------------------------------------------
# Ours
# ----------------------------------------------------------------------------------------
class OursWCSAC:
    """``WCSACLoss`` + the recipes' optimizer and target updater: one gradient update per :meth:`update`."""

    def __init__(self, critic, obs_dim, act_dim, hidden=(256, 256), cost_limit=0.5, alpha=1.0, gamma=0.99,
                 damping=10.0, lr=1e-3, safety_lr_multiplier=1.0, tau=0.005, **critic_cfg):
        actor = build_tanh_normal_actor(obs_dim, act_dim, -1.0, 1.0, hidden)
        qnet = build_state_action_critic(obs_dim, act_dim, hidden)
        cost_critic = make_cost_critic(critic, obs_dim, act_dim, hidden, gamma=gamma, **critic_cfg)
        self.loss = WCSACLoss(actor, qnet, cost_critic, cost_limit=cost_limit, alpha=alpha, gamma=gamma,
                              damping_scale=damping, safety_lr_multiplier=safety_lr_multiplier, action_dim=act_dim)
        self.optim = build_optimizer(self.loss, lr)
        self.updater = build_target_updater(self.loss, tau)

    def update(self, td):
        out = self.loss(td)
        total = out["loss_actor"] + out["loss_qvalue"] + out["loss_cost"] + out["loss_entropy"] + out["loss_safety"]
        self.optim.zero_grad(set_to_none=True)
        total.backward()
        self.optim.step()
        self.updater.step()
        return out


def make_batch(batch_size, obs_dim, act_dim, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": torch.randn(batch_size, obs_dim, generator=g),
            "action": torch.rand(batch_size, act_dim, generator=g) * 2 - 1,
            "next": {
                "observation": torch.randn(batch_size, obs_dim, generator=g),
                "reward": torch.randn(batch_size, 1, generator=g),
                "cost": torch.rand(batch_size, 1, generator=g),
                "terminated": torch.rand(batch_size, 1, generator=g) < 0.01,
                "done": torch.zeros(batch_size, 1, dtype=torch.bool),
            },
        },
        [batch_size],
    )


CONFIGS = {
    "SAC-Lag": dict(critic="expected", alpha=1.0, safety_lr_multiplier=1.0),
    "WCSAC-GS": dict(critic="gaussian", alpha=0.5, safety_lr_multiplier=50.0),
    # the recipes' IQN critic: one fraction draw per update (conf/critic/iqn.yaml)
    "WCSAC-IQN": dict(critic="iqn", alpha=0.5, safety_lr_multiplier=20.0, share_fractions=True),
    # the published code's draw: fresh fractions for every batch row
    "IQN-per-row": dict(critic="iqn", alpha=0.5, safety_lr_multiplier=20.0, share_fractions=False),
}


def _rate(impl, batches, n, clock=time.perf_counter):
    for i in range(3):
        impl.update(batches[i % len(batches)])
    start = clock()
    for i in range(n):
        impl.update(batches[i % len(batches)])
    return n / (clock() - start)


def _quartiles(values):
    q = statistics.quantiles(values, n=4, method="inclusive") if len(values) > 1 else [values[0]] * 3
    return q[0], q[2]


RUN_SETTINGS = {
    # name: (obs, act, hidden, batch, critic config, target speed-up)
    "Spy (IQN)": (1, 1, 16, 256, dict(critic="iqn", alpha=0.1, safety_lr_multiplier=20.0, share_fractions=True), 2.0),
    "SaGui-Static (SAC-Lag)": (44, 2, 32, 32, dict(critic="expected", alpha=1.0), 3.0),
    "2x256 (SAC-Lag)": (60, 2, 256, 256, dict(critic="expected", alpha=1.0), 0.95),
    "2x256 (IQN)": (60, 2, 256, 256, dict(critic="iqn", alpha=0.5, safety_lr_multiplier=20.0, share_fractions=True),
                    0.95),
}


class SequentialRuns:
    """``S`` single runs, one update each per :meth:`update` (what S processes would do, one after the other)."""

    def __init__(self, runs):
        self.runs = runs

    def update(self, batches):
        for run, td in zip(self.runs, batches):
            run.update(td)


class VectorizedRuns:
    """The same ``S`` runs as one :class:`VectorizedWCSAC` group; the stack of the S batches is timed too."""

    def __init__(self, runs, lr=1e-3, tau=0.005):
        from torchrl_safe.objectives import VectorizedWCSAC

        self.group = VectorizedWCSAC([r.loss for r in runs], lr=lr, tau=tau)

    def update(self, batches):
        self.group.update(torch.stack(batches))


def runs_main(args, clock=time.process_time):
    S = args.runs
    impls = {}
    for name, (obs, act, hidden, batch, cfg, _) in RUN_SETTINGS.items():
        cfg = dict(cfg)
        critic = cfg.pop("critic")
        seq = [OursWCSAC(critic, obs, act, (hidden, hidden), **cfg) for _ in range(S)]
        vec = [OursWCSAC(critic, obs, act, (hidden, hidden), **cfg) for _ in range(S)]
        data = [[make_batch(batch, obs, act, seed=10 * k + s) for s in range(S)] for k in range(4)]
        impls[(name, "sequential")] = (SequentialRuns(seq), data)
        impls[(name, "vectorized")] = (VectorizedRuns(vec), data)
    # As the twin comparison: each repeat times a setting's two implementations back to back (random order),
    # the table gives the median and quartiles of these paired ratios.
    rates = {k: [] for k in impls}
    ratios = {name: [] for name in RUN_SETTINGS}
    rng = random.Random(0)
    for rep in range(args.repeats):
        names = list(RUN_SETTINGS)
        rng.shuffle(names)
        for name in names:
            pair = ["sequential", "vectorized"] if rng.random() < 0.5 else ["vectorized", "sequential"]
            got = {}
            for who in pair:
                impl, data = impls[(name, who)]
                got[who] = _rate(impl, data, args.updates, clock)  # group updates/s = per-run updates/s
                rates[(name, who)].append(got[who])
            ratios[name].append(got["vectorized"] / got["sequential"])
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, S = {S} runs, {args.repeats} repeats x "
          f"{args.updates} updates per run, {'process CPU' if clock is time.process_time else 'wall'} clock; "
          f"per-run updates/s: median over repeats; speed-up: median [quartiles] of the paired ratios")
    print("| setting | sequential upd/s per run | vectorized upd/s per run | speed-up | target | |")
    print("|---|---|---|---|---|---|")
    for name, (*_, target) in RUN_SETTINGS.items():
        seq, vec = rates[(name, "sequential")], rates[(name, "vectorized")]
        ratio = statistics.median(ratios[name])
        lo, hi = _quartiles(ratios[name])
        print(f"| {name} | {statistics.median(seq):.1f} | {statistics.median(vec):.1f} | {ratio:.2f}x "
              f"[{lo:.2f}, {hi:.2f}] | >= {target:g}x | {'ok' if ratio >= target else 'MISS'} |")


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--updates", type=int, default=40, help="updates per timed block")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--obs", type=int, default=60)
    parser.add_argument("--act", type=int, default=2)
    parser.add_argument("--hidden", type=int, default=256)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch default)")
    parser.add_argument("--clock", choices=("cpu", "wall"), default="cpu",
                        help="cpu: this process's CPU time (robust to other processes on a shared machine); wall")
    parser.add_argument("--runs", type=int, default=0,
                        help="S > 0: per-run update rate of S vectorized runs vs S sequential single runs")
    args = parser.parse_args()
    clock = time.process_time if args.clock == "cpu" else time.perf_counter
    if args.threads:
        torch.set_num_threads(args.threads)
    keep_freed_memory()  # as the recipes do; process-wide, so both implementations get it
    torch.manual_seed(0)
    if args.runs:
        if args.runs < 1:
            raise SystemExit(f"--runs={args.runs} is not allowed: it must be a positive number of runs.")
        return runs_main(args, clock)
    hidden = (args.hidden, args.hidden)
    batches = [make_batch(args.batch, args.obs, args.act, seed=s) for s in range(4)]
    impls = {}
    for name, cfg in CONFIGS.items():
        cfg = dict(cfg)
        critic = cfg.pop("critic")
        impls[(name, "ours")] = OursWCSAC(critic, args.obs, args.act, hidden, **cfg)
        impls[(name, "twin")] = HandwrittenWCSAC(critic, args.obs, args.act, hidden, **cfg)
    # Each repeat times every algorithm's two implementations back to back (in alternating order), so
    # a ratio compares blocks run seconds apart; the table gives the median of these paired ratios
    # and their quartiles, and the median rates.
    rates = {k: [] for k in impls}
    ratios = {name: [] for name in CONFIGS}
    rng = random.Random(0)
    for rep in range(args.repeats):
        names = list(CONFIGS)
        rng.shuffle(names)
        for name in names:
            pair = ["ours", "twin"] if rng.random() < 0.5 else ["twin", "ours"]
            got = {who: _rate(impls[(name, who)], batches, args.updates, clock) for who in pair}
            for who, rate in got.items():
                rates[(name, who)].append(rate)
            ratios[name].append(got["ours"] / got["twin"])
    med = {k: statistics.median(v) for k, v in rates.items()}
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, batch {args.batch}, "
          f"obs {args.obs}, act {args.act}, hidden 2x{args.hidden}, {args.repeats} repeats x {args.updates} updates, "
          f"{args.clock} clock")
    print(f"{'algorithm':<11} {'ours upd/s':>11} {'twin upd/s':>11} {'ours/twin':>10} {'quartiles':>11} {'target':>7}")
    for name in CONFIGS:
        ratio = statistics.median(ratios[name])
        lo, hi = _quartiles(ratios[name])
        print(f"{name:<11} {med[(name, 'ours')]:>11.1f} {med[(name, 'twin')]:>11.1f} {ratio:>10.2f} "
              f"{lo:>5.2f}-{hi:<5.2f} {'ok' if ratio >= 0.9 else 'MISS':>7}")
    step = {k: 1.0 / v for k, v in med.items()}
    for iqn in ("WCSAC-IQN", "IQN-per-row"):
        ours = step[(iqn, "ours")] / step[("WCSAC-GS", "ours")]
        twin = step[(iqn, "twin")] / step[("WCSAC-GS", "twin")]
        print(f"{iqn} step / GS step: ours {ours:.2f} ({'ok' if ours <= 1.3 else 'MISS'}, target <= 1.3), twin {twin:.2f}")


if __name__ == "__main__":
    main()
