r"""How to batch S runs' networks: ``torch.func`` (``stack_module_state`` + ``vmap(functional_call)``) or batched products.

For S = 5 runs of a 2-hidden-layer ReLU MLP (obs + action in, one value out), the time of one forward +
backward of all S networks on their own batches ``[S, B, in]``:

* ``sequential``: S separate ``nn.Module`` calls (what S processes do, one after the other);
* ``vmap``: ``torch.func.vmap(functional_call)`` over ``stack_module_state`` parameters;
* ``baddbmm``: one ``torch.baddbmm`` per layer over ``[S, out, in]`` weights (the path
  :class:`~torchrl_safe.objectives.VectorizedWCSAC` takes, via :mod:`torchrl_safe.modules.functional`).

Settings: SaGui-Static (32x32, batch 32, 44 + 2 inputs), Spy (16x16, batch 256, 1 + 1), 2x256 (batch 256, 60 + 2).
Interleaved repeats, medians::

    PYTHONPATH=. python benchmarks/vmap_vs_bmm.py [--runs 5] [--repeats 7] [--calls 200] [--threads 1]
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time

import torch
from torch import nn
from torch.func import functional_call, stack_module_state, vmap

SETTINGS = {"SaGui-Static 32x32 / B 32": (46, 32, 32), "Spy 16x16 / B 256": (2, 16, 256),
            "2x256 / B 256": (62, 256, 256)}


def mlp(d_in, h):
    return nn.Sequential(nn.Linear(d_in, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(), nn.Linear(h, 1))


def make(d_in, h, S):
    nets = [mlp(d_in, h) for _ in range(S)]
    params, buffers = stack_module_state(nets)
    params = {k: v.detach().requires_grad_() for k, v in params.items()}
    base = copy.deepcopy(nets[0]).to("meta")

    def one(p, b, x):
        return functional_call(base, (p, b), (x,))

    vm = vmap(one)
    weights = [(params[f"{i}.weight"], params[f"{i}.bias"]) for i in (0, 2, 4)]

    def seq(x):
        return sum(net(x[s]).sum() for s, net in enumerate(nets))

    def vmapped(x):
        return vm(params, buffers, x).sum()

    def bmm(x):
        for i, (w, b) in enumerate(weights):
            x = torch.baddbmm(b.unsqueeze(-2), x, w.transpose(-1, -2))
            if i < 2:
                x = torch.relu(x)
        return x.sum()

    return {"sequential": seq, "vmap": vmapped, "baddbmm": bmm}


def timed(fn, x, calls):
    for _ in range(5):
        fn(x).backward()
    start = time.perf_counter()
    for _ in range(calls):
        fn(x).backward()
    return (time.perf_counter() - start) / calls * 1e3


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--calls", type=int, default=200)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    impls = {name: (make(d, h, args.runs), torch.randn(args.runs, b, d)) for name, (d, h, b) in SETTINGS.items()}
    times = {(n, k): [] for n, (fns, _) in impls.items() for k in fns}
    for rep in range(args.repeats):
        keys = list(times) if rep % 2 == 0 else list(reversed(list(times)))
        for n, k in keys:
            fns, x = impls[n]
            times[(n, k)].append(timed(fns[k], x, args.calls))
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, S = {args.runs}, forward + backward of all "
          f"S networks, ms per call: median [min, max] of {args.repeats} x {args.calls} calls")
    print("| setting | sequential | vmap(functional_call) | baddbmm | vmap / sequential | baddbmm / sequential |")
    print("|---|---|---|---|---|---|")
    for n in impls:
        m = {k: statistics.median(times[(n, k)]) for k in ("sequential", "vmap", "baddbmm")}
        cell = {k: f"{m[k]:.3f} [{min(times[(n, k)]):.3f}, {max(times[(n, k)]):.3f}]" for k in m}
        print(f"| {n} | {cell['sequential']} | {cell['vmap']} | {cell['baddbmm']} | "
              f"{m['vmap'] / m['sequential']:.2f} | {m['baddbmm'] / m['sequential']:.2f} |")


if __name__ == "__main__":
    main()
