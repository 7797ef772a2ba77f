"""Time one full TD3 update on CPU: td3_rl vs TorchRL's TD3Loss vs a plain eager loop.

An "update" is what TD3 does per env step: a critic step every call, and an actor
step plus a soft update of all targets every second call, all with Adam. Sizes are
the benchmark protocol's (docs/benchmarks.md): hidden 400-300, batch 256, obs 26, act 6.
The td3_rl row is the hook as the trainer runs it (hand-written gradients); the
"autograd backward" row is the same update with ``manual_grads=False``.

The implementations run in the same process, alternating, for several repeats;
the script prints the median ms per update of each, the ratios, and the minor page
faults per update (memory that the allocator gave back to the OS and touches
afresh). Run:

    .venv/bin/python benchmarks/bench_update.py                 # defaults below
    .venv/bin/python benchmarks/bench_update.py --repeats 9 --updates 200
    .venv/bin/python benchmarks/bench_update.py --isolate       # each measurement in a fresh process
    .venv/bin/python benchmarks/bench_update.py --openblas --threads 1   # GEMMs on numpy's OpenBLAS too
"""

from __future__ import annotations

import argparse
import copy
import json
import resource
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from td3_rl._fast.mkl_kernels import use_avx2_kernels

use_avx2_kernels()  # before torch loads, as td3-rl does (TD3_RL_MKL_AVX2=off: MKL's own kernels)

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torch import nn  # noqa: E402
from torchrl.data import Bounded  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from bench_train import child_result  # noqa: E402 - the same RESULT-line reader as the other benchmarks

OBS, ACT = 26, 6


def make_batches(n: int, batch: int, seed: int = 0) -> list[TensorDict]:
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(n):
        out.append(
            TensorDict(
                {
                    "observation": torch.randn(batch, OBS, generator=g),
                    "action": torch.rand(batch, ACT, generator=g) * 2 - 1,
                    "next": {
                        "observation": torch.randn(batch, OBS, generator=g),
                        "reward": torch.randn(batch, 1, generator=g),
                        "done": torch.zeros(batch, 1, dtype=torch.bool),
                        "terminated": torch.rand(batch, 1, generator=g) < 0.01,
                    },
                },
                [batch],
            )
        )
    return out


# ------------------------------------------------------------------ td3_rl
def td3_rl_update(
    hidden: tuple[int, ...],
    lr: float,
    *,
    adam: str = "lean",
    compile_losses: bool = False,
    matmul_dtype: torch.dtype | None = None,
    manual_grads: bool | None = None,
) -> Callable[[TensorDict], None]:
    """td3_rl's update as the trainer runs it (hand-written gradients).

    ``manual_grads=False`` (autograd's backward), ``adam="fused"|"foreach"`` (stock
    Adam) and ``compile_losses`` are the alternatives.
    """
    from td3_rl import TargetUpdater, TD3Loss, make_actor, make_critic
    from td3_rl._fast.optim import make_optimizers
    from td3_rl.trainers.hook import DelayedUpdateHook

    spec = Bounded(-1.0, 1.0, shape=(ACT,))
    loss = TD3Loss(
        make_actor(spec, OBS, hidden_sizes=hidden),
        make_critic(spec, OBS, hidden_sizes=hidden),
        action_spec=spec,
        matmul_dtype=matmul_dtype,
    )
    if adam == "lean":
        opt_q, opt_pi = make_optimizers(loss, lr_critic=lr, lr_actor=lr)
    else:  # stock torch.optim.Adam, "fused" or "foreach"
        kw = {adam: True}
        opt_q = torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=lr, **kw)
        opt_pi = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=lr, **kw)
    if compile_losses:
        loss.compile_losses()
    hook = DelayedUpdateHook(
        loss, opt_q, opt_pi, TargetUpdater(loss, tau=0.005), policy_delay=2, manual_grads=manual_grads
    )
    return hook.step


def td3_rl_bf16_update(hidden: tuple[int, ...], lr: float) -> Callable[[TensorDict], None]:
    """td3_rl with ``TD3Loss(matmul_dtype=torch.bfloat16)`` (config ``matmul_dtype='bfloat16'``).

    bf16 hidden-layer matrix products on fp32 master weights; output layers, target
    and losses in fp32. Not a fp32 figure: the fp32 comparisons use the row above.
    """
    return td3_rl_update(hidden, lr, matmul_dtype=torch.bfloat16)


def td3_rl_autograd_bmm_update(hidden: tuple[int, ...], lr: float) -> Callable[[TensorDict], None]:
    """Probe: td3_rl's autograd path with autograd's own bmm backward instead of ``batched_linear.BatchedLinear``.

    Autograd makes each stacked weight gradient as ``(hᵀ g)ᵀ``, a transposed layout
    that costs a strided copy when it is accumulated; ``BatchedLinear`` makes it as ``gᵀ h``.
    """
    import td3_rl._fast.batched_linear as bl

    class AutogradBmm:
        apply = staticmethod(bl.batched_linear)

    step = td3_rl_update(hidden, lr, manual_grads=False)  # BatchedLinear serves only autograd
    return _patched_during(step, (bl, "BatchedLinear", AutogradBmm))


def td3_rl_stock_plumbing_update(hidden: tuple[int, ...], lr: float) -> Callable[[TensorDict], None]:
    """Probe: td3_rl with its two Python shortcuts undone.

    Parameters are read with ``TensorDictParams.get`` (not ``fused_mlp._direct_leaves``)
    and gradients cleared with the stock ``Optimizer.zero_grad`` (not ``LeanAdam``'s loop).
    """
    import td3_rl._fast.fused_mlp as fused
    from td3_rl._fast.optim import LeanAdam

    step = td3_rl_update(hidden, lr)
    return _patched_during(
        step,
        (fused, "_direct_leaves", lambda params, keys: None),  # always the get() fallback
        (LeanAdam, "zero_grad", torch.optim.Optimizer.zero_grad),
    )


def td3_rl_out_of_place_backward_update(hidden: tuple[int, ...], lr: float) -> Callable[[TensorDict], None]:
    """Probe: td3_rl with the activations' backward out of place (``threshold_backward`` /
    ``tanh_backward`` allocating their result) instead of into the incoming gradient."""
    import td3_rl._fast.manual_grad as mg

    step = td3_rl_update(hidden, lr)

    def relu_fresh(g, out, threshold, grad_input):
        return mg._threshold_backward(g, out, threshold)

    def tanh_fresh(g, out, grad_input):
        return mg._tanh_backward(g, out)

    return _patched_during(step, (mg, "_threshold_backward_into", relu_fresh), (mg, "_tanh_backward_into", tanh_fresh))


def td3_rl_openblas_update(hidden: tuple[int, ...], lr: float) -> Callable[[TensorDict], None]:
    """Probe: td3_rl with its GEMMs through numpy's OpenBLAS (``openblas_gemms.py``), everything else on torch."""
    import openblas_gemms

    return _patched_during(td3_rl_update(hidden, lr), *openblas_gemms.patches())


def _patched_during(
    step: Callable[[TensorDict], TensorDict], *patches: tuple[Any, str, Any]
) -> Callable[[TensorDict], TensorDict]:
    """``step`` with each ``(owner, attribute, value)`` set for the call and restored after it."""

    def probe(batch: TensorDict) -> TensorDict:
        kept = [getattr(owner, name) for owner, name, _ in patches]
        for owner, name, value in patches:
            setattr(owner, name, value)
        try:
            return step(batch)
        finally:
            for (owner, name, _), value in zip(patches, kept):
                setattr(owner, name, value)

    return probe


# ----------------------------------------------------------------- torchrl
def torchrl_update(hidden: tuple[int, ...], lr: float) -> Callable[[TensorDict], None]:
    from torchrl.objectives import SoftUpdate, TD3Loss

    from td3_rl import make_actor, make_critic

    spec = Bounded(-1.0, 1.0, shape=(ACT,))
    loss = TD3Loss(
        make_actor(spec, OBS, hidden_sizes=hidden),
        make_critic(spec, OBS, hidden_sizes=hidden),
        action_spec=spec,
        loss_function="l2",
    )
    updater = SoftUpdate(loss, tau=0.005)
    opt_q = torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=lr)
    opt_pi = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=lr)
    count = [0]

    def step(batch: TensorDict) -> None:
        count[0] += 1
        lq, _ = loss.value_loss(batch)
        lq.backward()
        opt_q.step()
        opt_q.zero_grad()
        if count[0] % 2 == 0:
            lpi, _ = loss.actor_loss(batch)
            lpi.backward()
            opt_pi.step()
            opt_pi.zero_grad()
            updater.step()

    return step


# ------------------------------------------------------------- plain eager
def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def plain_update(hidden: tuple[int, ...], lr: float) -> Callable[[TensorDict], None]:
    """The textbook eager loop: separate modules, separate critic calls."""
    actor = _mlp([OBS, *hidden, ACT])
    q1, q2 = _mlp([OBS + ACT, *hidden, 1]), _mlp([OBS + ACT, *hidden, 1])
    actor_t, q1_t, q2_t = copy.deepcopy(actor), copy.deepcopy(q1), copy.deepcopy(q2)
    opt_pi = torch.optim.Adam(actor.parameters(), lr=lr)
    opt_q = torch.optim.Adam([*q1.parameters(), *q2.parameters()], lr=lr)
    pairs = [(actor_t, actor), (q1_t, q1), (q2_t, q2)]
    count = [0]

    def step(batch: TensorDict) -> None:
        count[0] += 1
        s, a = batch["observation"], batch["action"]
        s2, r = batch["next", "observation"], batch["next", "reward"]
        not_done = 1.0 - batch["next", "terminated"].float()
        with torch.no_grad():
            noise = (torch.randn_like(a) * 0.2).clamp(-0.5, 0.5)
            a2 = (torch.tanh(actor_t(s2)) + noise).clamp(-1.0, 1.0)
            sa2 = torch.cat([s2, a2], -1)
            y = r + 0.99 * not_done * torch.min(q1_t(sa2), q2_t(sa2))
        sa = torch.cat([s, a], -1)
        lq = F.mse_loss(q1(sa), y) + F.mse_loss(q2(sa), y)
        opt_q.zero_grad()
        lq.backward()
        opt_q.step()
        if count[0] % 2 == 0:
            lpi = -q1(torch.cat([s, torch.tanh(actor(s))], -1)).mean()
            opt_pi.zero_grad()
            lpi.backward()
            opt_pi.step()
            with torch.no_grad():
                for tgt, src in pairs:
                    for pt, ps in zip(tgt.parameters(), src.parameters()):
                        pt.mul_(0.995).add_(ps, alpha=0.005)

    return step


# ---------------------------------------------------------- GEMM-only floor
def gemm_floor(hidden: tuple[int, ...], batch: int) -> Callable[[TensorDict], None]:
    """Only the matrix products of one update (averaged actor cadence): a lower bound."""
    sizes_q = [OBS + ACT, *hidden, 1]
    sizes_pi = [OBS, *hidden, ACT]
    wq = [torch.randn(o, i) for i, o in zip(sizes_q[:-1], sizes_q[1:])]
    wp = [torch.randn(o, i) for i, o in zip(sizes_pi[:-1], sizes_pi[1:])]
    xq = [torch.randn(batch, i) for i in sizes_q[:-1]]
    xp = [torch.randn(batch, i) for i in sizes_pi[:-1]]
    gq = [torch.randn(batch, o) for o in sizes_q[1:]]
    gp = [torch.randn(batch, o) for o in sizes_pi[1:]]
    count = [0]

    def fwd(ws, xs):
        for w, x in zip(ws, xs):
            x @ w.t()

    def bwd(ws, xs, gs, weights=True):
        for w, x, g in zip(ws, xs, gs):
            g @ w
            if weights:
                g.t() @ x

    def step(_: TensorDict) -> None:
        count[0] += 1
        fwd(wp, xp)  # target actor
        fwd(wq, xq), fwd(wq, xq)  # two target critics
        fwd(wq, xq), fwd(wq, xq)  # two critics
        bwd(wq, xq, gq), bwd(wq, xq, gq)
        if count[0] % 2 == 0:
            fwd(wp, xp), fwd(wq, xq)  # actor, Q1
            bwd(wq, xq, gq, weights=False), bwd(wp, xp, gp)

    return step


def time_updates(step: Callable[[TensorDict], None], batches: list[TensorDict], n: int) -> float:
    """Median-free single measurement: ms per update over n updates."""
    return time_and_count(step, batches, n)[0]


def time_and_count(step: Callable[[TensorDict], None], batches: list[TensorDict], n: int) -> tuple[float, float]:
    """ms per update over n updates, and the process's minor page faults per update.

    Page faults count fresh memory being touched: an allocator that returns freed
    memory to the OS and asks for it again costs one fault per 4 KiB page.
    """
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    t0 = time.perf_counter()
    for i in range(n):
        step(batches[i % len(batches)])
    t1 = time.perf_counter()
    return (t1 - t0) / n * 1e3, (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / n


def implementations(args: argparse.Namespace, hidden: tuple[int, ...]) -> dict[str, Callable[[], Callable]]:
    """The rows to time, by name, as factories of update steps (built only where they run)."""
    rows: dict[str, Callable[[], Callable]] = {
        "td3_rl": lambda: td3_rl_update(hidden, 1e-3),
        "td3_rl, autograd backward": lambda: td3_rl_update(hidden, 1e-3, manual_grads=False),
        "torchrl TD3Loss+SoftUpdate": lambda: torchrl_update(hidden, 1e-3),
        "plain eager PyTorch": lambda: plain_update(hidden, 1e-3),
        "matrix products only": lambda: gemm_floor(hidden, args.batch),
    }
    if args.bf16:
        rows["td3_rl, matmul_dtype=bfloat16"] = lambda: td3_rl_bf16_update(hidden, 1e-3)
        rows["td3_rl, bfloat16, autograd backward"] = lambda: td3_rl_update(
            hidden, 1e-3, matmul_dtype=torch.bfloat16, manual_grads=False
        )
    if args.probes:
        rows["td3_rl autograd, bmm backward (probe)"] = lambda: td3_rl_autograd_bmm_update(hidden, 1e-3)
        rows["td3_rl, stock fused Adam (probe)"] = lambda: td3_rl_update(hidden, 1e-3, adam="fused")
        rows["td3_rl, foreach Adam (probe)"] = lambda: td3_rl_update(hidden, 1e-3, adam="foreach")
        rows["td3_rl, compiled losses (probe)"] = lambda: td3_rl_update(hidden, 1e-3, compile_losses=True)
        rows["td3_rl, get() and stock zero_grad (probe)"] = lambda: td3_rl_stock_plumbing_update(hidden, 1e-3)
        rows["td3_rl, out-of-place activation backward (probe)"] = lambda: td3_rl_out_of_place_backward_update(
            hidden, 1e-3
        )
    if args.openblas:
        rows["td3_rl, GEMMs on numpy's OpenBLAS (probe)"] = lambda: td3_rl_openblas_update(hidden, 1e-3)
    return rows


def _child(args: argparse.Namespace, make: Callable[[], Callable]) -> dict[str, float]:
    """``--isolate``'s measurement process: one row, warmed up, timed once; prints a RESULT line."""
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    batches = make_batches(16, args.batch)
    step = make()
    time_updates(step, batches, args.warmup)
    ms, pf = time_and_count(step, batches, args.updates)
    print("RESULT " + json.dumps({"ms": ms, "faults": pf}), flush=True)
    return {args.child: ms}


def _isolated(args: argparse.Namespace, name: str) -> tuple[float, float]:
    """One measurement of row ``name`` in a fresh process (its own heap and caches)."""
    cmd = [
        sys.executable,
        __file__,
        "--child",
        name,
        "--hidden",
        *map(str, args.hidden),
        "--batch",
        str(args.batch),
        "--threads",
        str(args.threads),
        "--updates",
        str(args.updates),
        "--warmup",
        str(args.warmup),
    ]
    cmd += ["--bf16"] * args.bf16 + ["--probes"] * args.probes + ["--openblas"] * args.openblas
    out = child_result(cmd, name)
    return out["ms"], out["faults"]


def main(argv: list[str] | None = None) -> dict[str, float]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--hidden", type=int, nargs="+", default=[400, 300], help="hidden widths (default 400 300)")
    p.add_argument("--batch", type=int, default=256, help="batch size (default 256)")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    p.add_argument("--updates", type=int, default=100, help="updates per timed block (default 100)")
    p.add_argument("--repeats", type=int, default=7, help="alternating repeats; medians are reported (default 7)")
    p.add_argument("--warmup", type=int, default=30, help="untimed updates per implementation first (default 30)")
    p.add_argument(
        "--bf16",
        action="store_true",
        help="also time td3_rl with bf16 hidden-layer matrix products (matmul_dtype=bfloat16), "
        "with hand-written gradients and with autograd",
    )
    p.add_argument(
        "--probes",
        action="store_true",
        help="also time td3_rl's autograd path with autograd's bmm backward, td3_rl with stock fused / foreach Adam, "
        "and with torch.compile'd losses (which run on autograd): the alternatives",
    )
    p.add_argument(
        "--openblas",
        action="store_true",
        help="also time td3_rl with its GEMMs on numpy's OpenBLAS, at --threads OpenBLAS threads "
        "(needs threadpoolctl, in the bench extra)",
    )
    p.add_argument(
        "--isolate",
        action="store_true",
        help="run every measurement in its own process (each row with its own heap), still alternating",
    )
    p.add_argument("--child", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    hidden = tuple(args.hidden)
    if args.openblas:
        import openblas_gemms

        openblas_gemms.limit_openblas(args.threads)
    factories = implementations(args, hidden)
    if args.child:
        return _child(args, factories[args.child])
    names = list(factories)
    times: dict[str, list[float]] = {k: [] for k in names}
    faults: dict[str, list[float]] = {k: [] for k in names}
    if args.isolate:
        measure = lambda name: _isolated(args, name)  # noqa: E731 - a fresh process per measurement
    else:
        torch.set_num_threads(args.threads)
        torch.manual_seed(0)
        batches = make_batches(16, args.batch)
        impls = {name: make() for name, make in factories.items()}
        for step in impls.values():
            time_updates(step, batches, args.warmup)
        measure = lambda name: time_and_count(impls[name], batches, args.updates)  # noqa: E731
    for r in range(args.repeats):
        order = names[r % len(names) :] + names[: r % len(names)]  # rotate who goes first
        for name in order:
            ms, pf = measure(name)
            times[name].append(ms)
            faults[name].append(pf)
    med = {k: statistics.median(v) for k, v in times.items()}
    print(
        f"TD3 update, CPU, {args.threads} threads, hidden {hidden}, batch {args.batch}, obs {OBS}, act {ACT}, "
        "malloc glibc defaults"
        f"{', each measurement in its own process' if args.isolate else ''}"
    )
    print(f"{args.repeats} alternating repeats x {args.updates} updates; median ms/update (min-max)")
    print(f"{'implementation':40s} {'ms/update':>10s} {'range':>15s} {'td3_rl / this':>14s} {'faults/update':>14s}")
    for k in names:
        lo, hi = min(times[k]), max(times[k])
        pf = statistics.median(faults[k])
        print(f"{k:40s} {med[k]:10.2f} {lo:7.2f}-{hi:<7.2f} {med['td3_rl'] / med[k]:14.2f} {pf:14.0f}")
    return med


if __name__ == "__main__":
    main()
