"""Training-phase throughput (env steps/s) of TD3 loops, side by side.

Protocol (docs/benchmarks.md): HalfCheetahBulletEnv-v0, hidden 400-300, batch 256, one
update per env step, Adam lr 1e-3, CPU, 2 threads. Each implementation runs
``--random`` uniform-random steps (not timed), then ``--steps`` training steps;
the rate is measured over the training steps only. Every measurement runs in its
own subprocess (same threads, fresh memory), implementations alternate, and the
medians over ``--repeats`` are reported with the ratios.

Implementations:

1. ``td3_rl``: ``td3_rl.trainers.training.build_trainer`` as the recipes run it;
2. ``sb3``: Stable-Baselines3 TD3 with the same settings (``pip install .[bench]``);
3. ``torchrl``: TorchRL's pieces as its docs assemble them: ``TD3Loss``,
   ``SoftUpdate``, ``Collector``, ``TensorDictReplayBuffer(LazyTensorStorage)``;
4. ``plain``: a textbook eager PyTorch TD3 loop on the raw gymnasium env;
5. ``td3_rl_bf16`` (only with ``--only``): 1. with ``matmul_dtype='bfloat16'``;
6. ``td3_rl_compile`` (only with ``--only``): 1. with ``TD3Loss.compile_losses()``
   (the compilation, at the first updates, is not in the timed steps);
   ``td3_rl_mkl_own`` (only with ``--only``): 1. on MKL's own kernels
   (``TD3_RL_MKL_AVX2=off``), where 1. runs MKL's AVX2 kernels on an AVX2 CPU that is not
   Intel's, as the ``td3-rl`` command does (``td3_rl/_fast/mkl_kernels.py``);
   ``sb3_avx2`` (only with ``--only``): 2. given those AVX2 kernels too;
7. the internals rows (with ``--only`` or, all of them, ``--internals``): 1. with
   exactly one of td3_rl's speed internals (``td3_rl._fast``) undone, so that the
   ratio to 1. is what that internal buys a training run:

   - ``td3_rl_without_fused_program``: the loss's reference network calls
     (TensorDict modules, ``torch.vmap``) instead of the fused MLP programs; the
     hand-written backward needs the programs, so autograd runs too;
   - ``td3_rl_without_manual_grads`` (also ``td3_rl_autograd``): ``manual_grads=False``,
     autograd's backward on the fused programs;
   - ``td3_rl_without_lean_adam``: stock ``torch.optim.Adam(fused=True)`` (the same
     kernel, parameters and hyperparameters) instead of ``LeanAdam``;
   - ``td3_rl_without_replay_reader``: training batches from ``buffer.sample()``
     instead of ``UniformBatchReader``'s direct read;
   - ``td3_rl_without_flush`` (also ``td3_rl_no_flush``): ``flush_denormal=False``
     (subnormal floats computed, PyTorch's default);
   - ``td3_rl_without_lean_collector``: ``collector='torchrl'`` (TorchRL's
     ``Collector``) instead of ``TransitionCollector``;

   ``--internals`` runs 1. and every internals row, then prints for each internal
   what it buys (steps/s with it / steps/s without it) and whether that is at
   least 2%.

8. ``cleanrl``: CleanRL's ``cleanrl/td3_continuous_action.py`` (eager PyTorch, SB3's replay
   buffer), from https://github.com/vwxyzjn/cleanrl;
9. ``leanrl``: LeanRL's ``leanrl/td3_continuous_action_torchcompile.py --compile`` (no CUDA
   graphs on the CPU), from https://github.com/pytorch-labs/LeanRL.

The peers' scripts are baselines, not part of td3_rl: bring each in, unedited, under
``--peers DIR`` (default: ``$TD3_RL_PEERS``, else ``peers/`` at the repository root, which
git ignores) at its path in its repository, i.e. ``DIR/cleanrl/td3_continuous_action.py``
and ``DIR/leanrl/td3_continuous_action_torchcompile.py``; their imports (``tyro``,
``tensorboard``) come with ``pip install .[bench]``. A row whose script is missing is
skipped with a line saying how to bring it in. ``benchmarks/peer_runner.py`` runs each
script with the protocol's settings (the task, hidden 400-300 instead of their 256-256,
batch 256, Adam lr 1e-3, ``--random`` steps before learning starts, one env, 2 threads, no
video or tracking, in a temporary directory).

How a rate is measured (``--method``):

- ``in-process`` (the default without peer rows): inside the child process, over the
  training steps only, as described above;
- ``two-run`` (the default when ``cleanrl`` or ``leanrl`` is among the rows, for every
  row then): each row runs as two whole processes, ``--random`` + ``--short-steps`` and
  ``--random`` + ``--steps`` steps, and the rate is ``(steps - short_steps) / (t_long -
  t_short)`` over the processes' wall times: start-up, the random phase and LeanRL's
  compilation (each run compiles from an empty inductor cache) cancel, as far as they
  take the same time in both runs. The two runs swap order every other repeat. Every
  row also prints the in-process rate of its long run: td3_rl and SB3 time their
  training steps; the peers' scripts, which cannot be edited, are timed by
  ``peer_runner.py --time-from`` over the steps after ``--random`` + ``--short-steps``,
  past LeanRL's compilation, whose length varies by seconds from run to run and so does
  not quite cancel in the difference. The pairing is printed both ways.

The header names the CPU (model, logical CPUs, whether AVX2, AVX-512F and AMX are
present), and ``td3_rl / this`` is the ratio against each row.

The td3_rl rows flush subnormal floats to zero while training (``flush_denormal``,
on by default in td3_rl); the peers run as they ship, with PyTorch's default.

Run::

    .venv/bin/python benchmarks/bench_train.py                  # full comparison
    .venv/bin/python benchmarks/bench_train.py --buffer-sweep   # td3_rl at 10k vs 1M buffer
    .venv/bin/python benchmarks/bench_train.py --internals      # what each speed internal buys
    .venv/bin/python benchmarks/bench_train.py --only td3_rl --repeats 1
    .venv/bin/python benchmarks/bench_train.py --only td3_rl td3_rl_bf16 sb3
    .venv/bin/python benchmarks/bench_train.py --only td3_rl td3_rl_compile
    .venv/bin/python benchmarks/bench_train.py --only td3_rl td3_rl_no_flush --steps 6000
    .venv/bin/python benchmarks/bench_train.py --only td3_rl sb3 torchrl plain td3_rl_autograd
    .venv/bin/python benchmarks/bench_train.py --only td3_rl sb3 cleanrl leanrl --peers /path/to/peers
"""

from __future__ import annotations

import argparse
import copy
import importlib.util
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

TASK_ID = "HalfCheetahBulletEnv-v0"
HIDDEN = (400, 300)
BATCH = 256
LR = 1e-3
KEEP_AT = 1.02  # an internal stays where it buys at least 2% of training steps/s


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


# ---------------------------------------------------------------- td3_rl
@dataclass(frozen=True)
class Variant:
    """A td3_rl row: the trainer as the recipes build it, with one thing changed.

    Attributes:
        what: the change, for the tables.
        config: ``TD3Config`` fields set differently.
        patch: applied to the built trainer, before it trains.
        internal: the speed internal this row measures, if it is one.
    """

    what: str
    config: dict[str, Any] = field(default_factory=dict)
    patch: Callable[[Any], None] | None = None
    internal: str | None = None


def _compile_losses(trainer) -> None:
    trainer.td3.loss.compile_losses()  # the hook calls the loss's methods, now compiled


def _without_fused_program(trainer) -> None:
    # The loss falls back to its reference calls; the hook's hand-written backward
    # needs the fused programs (manual_update.supports), so autograd runs as well.
    trainer.td3.loss._fused_calls = None


def stock_fused_adam(lean):
    """``torch.optim.Adam(fused=True)`` over ``lean``'s parameter groups, learning rates and
    hyperparameters (checked equal); ``lean`` must not have stepped yet."""
    import torch

    if lean.state:
        raise RuntimeError("swap the optimizer before its first step (its state would be lost)")
    stock = torch.optim.Adam([{"params": g["params"], "lr": g["lr"]} for g in lean.param_groups], fused=True)
    for mine, theirs in zip(lean.param_groups, stock.param_groups):
        differ = {k for k in mine if k != "params" and mine[k] != theirs.get(k)}
        if differ:
            raise RuntimeError(f"stock Adam would differ from {type(lean).__name__} in {sorted(differ)}")
    return stock


def _without_lean_adam(trainer) -> None:
    hook = trainer.td3.hook  # the optimizers live in the hook (and its checkpoints)
    hook.critic_optimizer = stock_fused_adam(hook.critic_optimizer)
    hook.actor_optimizer = stock_fused_adam(hook.actor_optimizer)


def _without_replay_reader(trainer) -> None:
    reader = trainer.td3.batch_reader  # the trainer's process_optim_batch calls reader.sample()
    reader.sample = reader.buffer.sample


_NO_FLUSH = Variant(
    "flush_denormal=False (subnormal floats computed)",
    config={"flush_denormal": False},
    internal="subnormal flushing",
)
_AUTOGRAD = Variant(
    "manual_grads=False (autograd's backward)", config={"manual_grads": False}, internal="hand-written backward"
)
TD3_RL_ROWS: dict[str, Variant] = {
    "td3_rl": Variant("as the recipes run it (threads=0: the count chosen while training)"),
    "td3_rl_2_threads": Variant("threads=2, fixed", config={"threads": 2}),
    "td3_rl_mkl_own": Variant("MKL's own kernels (TD3_RL_MKL_AVX2=off)"),
    "td3_rl_bf16": Variant("matmul_dtype='bfloat16'", config={"matmul_dtype": "bfloat16"}),
    "td3_rl_compile": Variant("TD3Loss.compile_losses()", patch=_compile_losses),
    "td3_rl_no_flush": _NO_FLUSH,
    "td3_rl_autograd": _AUTOGRAD,
    # One speed internal undone per row (--internals runs them all).
    "td3_rl_without_fused_program": Variant(
        "reference network calls (TensorDict modules, vmap) and autograd",
        patch=_without_fused_program,
        internal="fused program",
    ),
    "td3_rl_without_manual_grads": _AUTOGRAD,
    "td3_rl_without_lean_adam": Variant("torch.optim.Adam(fused=True)", patch=_without_lean_adam, internal="LeanAdam"),
    "td3_rl_without_replay_reader": Variant("buffer.sample()", patch=_without_replay_reader, internal="replay reader"),
    "td3_rl_without_flush": _NO_FLUSH,
    "td3_rl_without_lean_collector": Variant(
        "collector='torchrl' (torchrl.collectors.Collector)", config={"collector": "torchrl"}, internal="lean collector"
    ),
}
# --internals: td3_rl and one row per internal (the aliases td3_rl_autograd / td3_rl_no_flush left out).
INTERNAL_ROWS = tuple(name for name, v in TD3_RL_ROWS.items() if v.internal and name.startswith("td3_rl_without_"))


def build_td3_rl(
    variant: str,
    *,
    random_steps: int,
    steps: int,
    buffer: int,
    frames_per_batch: int,
    run_dir: str | Path,
    task: str = "halfcheetah",
    hidden: tuple[int, ...] = HIDDEN,
    batch: int = BATCH,
    threads: int = 0,
):
    """The trainer of a td3_rl row (``TD3_RL_ROWS``), built and patched, not yet trained."""
    from td3_rl import TD3Config
    from td3_rl.trainers.training import build_trainer

    row = TD3_RL_ROWS[variant]
    settings = {
        "task": task,
        "total_steps": random_steps + steps,
        "init_random_steps": random_steps,
        "batch_size": batch,
        "hidden_sizes": hidden,
        "lr_actor": LR,
        "lr_critic": LR,
        "buffer_size": buffer,
        "frames_per_batch": frames_per_batch,
        "eval_every": 0,
        "eval_episodes": 1,
        "checkpoint_every": 0,
        "progress": False,
        "run_dir": str(run_dir),
        "threads": threads,
    }
    trainer = build_trainer(TD3Config(**{**settings, **row.config}))
    if row.patch is not None:
        row.patch(trainer)
    return trainer


def run_td3_rl(random_steps: int, steps: int, buffer: int, frames_per_batch: int, variant: str = "td3_rl") -> dict:
    marks: list[tuple[int, float]] = []
    with tempfile.TemporaryDirectory() as tmp:
        trainer = build_td3_rl(
            variant,
            random_steps=random_steps,
            steps=steps,
            buffer=buffer,
            frames_per_batch=frames_per_batch,
            run_dir=Path(tmp) / "run",
        )

        def mark(batch):  # after collection, before this batch's updates
            marks.append((int(trainer.collected_frames), time.perf_counter()))

        trainer.register_op("pre_steps_log", mark)
        trainer.train()
        trainer.td3.eval_env.close()
        # What the full-capacity storage reserves (RSS grows only as it fills).
        storage = trainer.td3.replay_buffer.storage._storage
        buffer_mib = storage.bytes() / 2**20
    # marks[k] = frames after batch k; updates of batch k run after marks[k].
    start = next(i for i, (f, _) in enumerate(marks) if f > random_steps)
    f0, t0 = marks[start]
    f1, t1 = marks[-1]
    return {"steps_per_s": (f1 - f0) / (t1 - t0), "peak_rss_mib": _peak_rss_mib(), "buffer_mib": buffer_mib}


# ------------------------------------------------------------------- SB3
def run_sb3(random_steps: int, steps: int, buffer: int, frames_per_batch: int) -> dict:
    import gymnasium as gym
    import numpy as np
    import pybullet_envs_gymnasium  # noqa: F401  (registers the tasks)
    from stable_baselines3 import TD3
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.noise import NormalActionNoise

    env = gym.make(TASK_ID)
    n_act = env.action_space.shape[0]
    marks: dict[str, float] = {}

    class Mark(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps == random_steps + 1:
                marks["t0"] = time.perf_counter()
            return True

    model = TD3(
        "MlpPolicy",
        env,
        learning_rate=LR,
        buffer_size=buffer,
        learning_starts=random_steps,
        batch_size=BATCH,
        tau=0.005,
        gamma=0.99,
        train_freq=1,
        gradient_steps=1,
        action_noise=NormalActionNoise(np.zeros(n_act), 0.1 * np.ones(n_act)),
        policy_delay=2,
        target_policy_noise=0.2,
        target_noise_clip=0.5,
        policy_kwargs={"net_arch": list(HIDDEN)},
        device="cpu",
        seed=0,
        verbose=0,
    )
    model.learn(total_timesteps=random_steps + steps, callback=Mark())
    t1 = time.perf_counter()
    return {"steps_per_s": (steps - 1) / (t1 - marks["t0"]), "peak_rss_mib": _peak_rss_mib()}


# --------------------------------------------------------------- torchrl
def run_torchrl(random_steps: int, steps: int, buffer: int, frames_per_batch: int) -> dict:
    import pybullet_envs_gymnasium  # noqa: F401
    import torch
    from tensordict.nn import TensorDictModule, TensorDictSequential
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    from torchrl.envs import Compose, DoubleToFloat, GymEnv, InitTracker, StepCounter, TransformedEnv
    from torchrl.modules import MLP, AdditiveGaussianModule, TanhModule
    from torchrl.objectives import SoftUpdate, TD3Loss

    env = TransformedEnv(GymEnv(TASK_ID), Compose(DoubleToFloat(), StepCounter(), InitTracker()))
    spec = env.action_spec
    n_obs, n_act = env.observation_spec["observation"].shape[-1], spec.shape[-1]
    actor = TensorDictSequential(
        TensorDictModule(MLP(n_obs, n_act, num_cells=list(HIDDEN)), ["observation"], ["param"]),
        TanhModule(["param"], ["action"], spec=spec),
    )
    critic = TensorDictModule(
        MLP(n_obs + n_act, 1, num_cells=list(HIDDEN)), ["observation", "action"], ["state_action_value"]
    )
    policy = TensorDictSequential(
        actor, AdditiveGaussianModule(spec, sigma_init=0.1, sigma_end=0.1, annealing_num_steps=1)
    )
    loss = TD3Loss(actor, critic, action_spec=spec, loss_function="l2")
    loss.make_value_estimator(gamma=0.99)
    updater = SoftUpdate(loss, tau=0.005)
    opt_q = torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=LR)
    opt_pi = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=LR)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(buffer), batch_size=BATCH)
    collector = Collector(
        env,
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=random_steps + steps,
        init_random_frames=random_steps,
    )
    n_updates, t0, frames = 0, None, 0
    for batch in collector:
        rb.extend(batch.reshape(-1))
        frames += batch.numel()
        if frames <= random_steps:
            continue
        if t0 is None:
            t0, f0 = time.perf_counter(), frames - batch.numel()
        for _ in range(batch.numel()):
            n_updates += 1
            lq, _ = loss.value_loss(rb.sample())
            lq.backward()
            opt_q.step()
            opt_q.zero_grad()
            if n_updates % 2 == 0:
                lpi, _ = loss.actor_loss(rb.sample())
                lpi.backward()
                opt_pi.step()
                opt_pi.zero_grad()
                updater.step()
    t1 = time.perf_counter()
    collector.shutdown()
    return {"steps_per_s": (frames - f0) / (t1 - t0), "peak_rss_mib": _peak_rss_mib()}


# ----------------------------------------------------------------- plain
def run_plain(random_steps: int, steps: int, buffer: int, frames_per_batch: int) -> dict:
    import gymnasium as gym
    import pybullet_envs_gymnasium  # noqa: F401
    import torch
    import torch.nn.functional as F
    from torch import nn

    def mlp(sizes):
        layers = []
        for i in range(len(sizes) - 1):
            layers.append(nn.Linear(sizes[i], sizes[i + 1]))
            if i < len(sizes) - 2:
                layers.append(nn.ReLU())
        return nn.Sequential(*layers)

    env = gym.make(TASK_ID)
    n_obs, n_act = env.observation_space.shape[0], env.action_space.shape[0]
    actor, q1, q2 = mlp([n_obs, *HIDDEN, n_act]), mlp([n_obs + n_act, *HIDDEN, 1]), mlp([n_obs + n_act, *HIDDEN, 1])
    actor_t, q1_t, q2_t = copy.deepcopy(actor), copy.deepcopy(q1), copy.deepcopy(q2)
    opt_pi = torch.optim.Adam(actor.parameters(), lr=LR)
    opt_q = torch.optim.Adam([*q1.parameters(), *q2.parameters()], lr=LR)
    S, A = torch.zeros(buffer, n_obs), torch.zeros(buffer, n_act)
    R, S2, ND = torch.zeros(buffer, 1), torch.zeros(buffer, n_obs), torch.zeros(buffer, 1)
    size = ptr = 0
    obs, _ = env.reset(seed=0)
    total = random_steps + steps
    t0 = None
    for t in range(total):
        if t == random_steps:
            t0 = time.perf_counter()
        if t < random_steps:
            a = env.action_space.sample()
        else:
            with torch.no_grad():
                a_t = torch.tanh(actor(torch.as_tensor(obs)))
                a = (a_t + 0.1 * torch.randn(n_act)).clamp(-1, 1).numpy()
        obs2, r, term, trunc, _ = env.step(a)
        S[ptr], A[ptr], R[ptr, 0], S2[ptr], ND[ptr, 0] = (
            torch.as_tensor(obs),
            torch.as_tensor(a),
            r,
            torch.as_tensor(obs2),
            1.0 - float(term),
        )
        ptr, size = (ptr + 1) % buffer, min(size + 1, buffer)
        obs = obs2
        if term or trunc:
            obs, _ = env.reset()
        if t < random_steps:
            continue
        idx = torch.randint(0, size, (BATCH,))
        s, a_b, r_b, s2, nd = S[idx], A[idx], R[idx], S2[idx], ND[idx]
        with torch.no_grad():
            noise = (torch.randn_like(a_b) * 0.2).clamp(-0.5, 0.5)
            a2 = (torch.tanh(actor_t(s2)) + noise).clamp(-1, 1)
            y = r_b + 0.99 * nd * torch.min(q1_t(torch.cat([s2, a2], 1)), q2_t(torch.cat([s2, a2], 1)))
        sa = torch.cat([s, a_b], 1)
        lq = F.mse_loss(q1(sa), y) + F.mse_loss(q2(sa), y)
        opt_q.zero_grad()
        lq.backward()
        opt_q.step()
        if (t - random_steps) % 2 == 1:
            lpi = -q1(torch.cat([s, torch.tanh(actor(s))], 1)).mean()
            opt_pi.zero_grad()
            lpi.backward()
            opt_pi.step()
            with torch.no_grad():
                for tgt, src in ((actor_t, actor), (q1_t, q1), (q2_t, q2)):
                    for pt, ps in zip(tgt.parameters(), src.parameters()):
                        pt.lerp_(ps, 0.005)
    t1 = time.perf_counter()
    return {"steps_per_s": steps / (t1 - t0), "peak_rss_mib": _peak_rss_mib()}


RUNNERS = {"sb3": run_sb3, "torchrl": run_torchrl, "plain": run_plain, "sb3_avx2": run_sb3}


# ----------------------------------------------------------------- peers
ROOT = Path(__file__).resolve().parents[1]
PEER_RUNNER = Path(__file__).resolve().with_name("peer_runner.py")


@dataclass(frozen=True)
class Peer:
    """A peer's single-file TD3 script, run by ``peer_runner.py`` as a baseline.

    Attributes:
        repo: its GitHub repository.
        path: the script's path in the repository, and under ``--peers``.
        needs: modules it imports beyond td3_rl's own dependencies.
        args: its command line for ``(total steps, random steps, buffer)``.
    """

    repo: str
    path: str
    needs: tuple[str, ...]
    args: Callable[[int, int, int], list[str]]

    def bring_in(self, peers: Path) -> str:
        return (
            f"git clone https://github.com/{self.repo} && mkdir -p {peers / Path(self.path).parent} && "
            f"cp {self.repo.split('/')[1]}/{self.path} {peers / self.path}"
        )


def _common_args(total: int, random_steps: int, buffer: int) -> list[str]:
    return [
        "--env-id",
        TASK_ID,
        "--total-timesteps",
        str(total),
        "--learning-starts",
        str(random_steps),
        "--batch-size",
        str(BATCH),
        "--learning-rate",
        str(LR),
        "--buffer-size",
        str(buffer),
    ]


def _cleanrl_args(total: int, random_steps: int, buffer: int) -> list[str]:
    # argparse with strtobool flags
    return [
        *_common_args(total, random_steps, buffer),
        "--cuda",
        "False",
        "--track",
        "False",
        "--capture-video",
        "False",
    ]


def _leanrl_args(total: int, random_steps: int, buffer: int) -> list[str]:
    # tyro: each bool field has --x / --no-x; CUDA graphs need CUDA
    return [
        *_common_args(total, random_steps, buffer),
        "--no-cuda",
        "--no-capture-video",
        "--compile",
        "--no-cudagraphs",
    ]


PEERS = {
    "cleanrl": Peer("vwxyzjn/cleanrl", "cleanrl/td3_continuous_action.py", ("tensorboard",), _cleanrl_args),
    "leanrl": Peer("pytorch-labs/LeanRL", "leanrl/td3_continuous_action_torchcompile.py", ("tyro",), _leanrl_args),
}


def default_peers_dir() -> Path:
    """``$TD3_RL_PEERS`` if set, else ``peers/`` at the repository root (git-ignored)."""
    return Path(os.environ.get("TD3_RL_PEERS") or ROOT / "peers")


def peer_missing(name: str, peers: Path) -> str | None:
    """Why row ``name`` cannot run (one line, with how to fix it), or None when it can."""
    peer = PEERS[name]
    script = peers / peer.path
    if not script.is_file():
        return f"skipped {name}: no {script}; bring it in with: {peer.bring_in(peers)} (or pass --peers DIR)"
    lacking = [m for m in peer.needs if importlib.util.find_spec(m) is None]
    if lacking:
        return f"skipped {name}: it imports {', '.join(lacking)}; pip install -e '.[bench]'"
    return None


def peer_command(
    name: str,
    peers: Path,
    total: int,
    random_steps: int,
    buffer: int,
    threads: int = 2,
    time_from: int | None = None,
) -> list[str]:
    peer = PEERS[name]
    script = peers / peer.path
    hidden = [str(h) for h in HIDDEN]
    timing = ["--time-from", str(time_from)] if time_from is not None else []
    return [
        sys.executable,
        str(PEER_RUNNER),
        str(script),
        "--threads",
        str(threads),
        "--hidden",
        *hidden,
        *timing,
        "--",
        *peer.args(total, random_steps, buffer),
    ]


def timed_process(cmd: list[str], what: str, marker: str, cwd: str | None = None, env: dict | None = None):
    """Run ``cmd`` to its end: (wall seconds of the whole process, the JSON of its ``marker`` line)."""
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd, env=env)
    seconds = time.perf_counter() - t0
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith(marker + " "):
            return seconds, json.loads(line[len(marker) + 1 :])
    raise RuntimeError(f"{what} failed (exit {proc.returncode}):\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}")


def run_whole(impl: str, args: argparse.Namespace, steps: int, buffer: int) -> tuple[float, dict]:
    """One whole process of row ``impl`` with ``--random`` + ``steps`` steps: (seconds, its result)."""
    if impl not in PEERS:
        return timed_process(child_command(impl, args, buffer, steps), impl, "RESULT")
    with tempfile.TemporaryDirectory(prefix=f"bench_{impl}_") as tmp:
        # The script writes (CleanRL's TensorBoard runs/) under its working directory, and
        # every run compiles from an empty inductor cache so that compilation cancels.
        env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": str(Path(tmp) / "inductor")}
        # Past the short run's steps the compilation is over: the long run times itself from there.
        cmd = peer_command(
            impl, args.peers, args.random + steps, args.random, buffer, time_from=args.random + args.short_steps
        )
        return timed_process(cmd, impl, "PEER_RESULT", cwd=tmp, env=env)


def two_run_rate(short: tuple[int, float], long: tuple[int, float]) -> float:
    """Training steps/s from two whole runs ``(training steps, seconds)`` that differ only in steps.

    Example:
        >>> two_run_rate((500, 40.0), (2000, 100.0))
        25.0
    """
    (n1, t1), (n2, t2) = short, long
    if n2 <= n1 or t2 <= t1:
        raise RuntimeError(
            f"the longer run ({n2} steps, {t2:.1f} s) must take longer than the shorter ({n1}, {t1:.1f} s)"
        )
    return (n2 - n1) / (t2 - t1)


def measure_two_run(impl: str, args: argparse.Namespace, buffer: int | None = None, long_first: bool = False) -> dict:
    """Row ``impl``'s training steps/s as the difference of a short and a long whole-process run."""
    buffer = buffer or args.buffer
    runs = {}
    for steps in (args.steps, args.short_steps) if long_first else (args.short_steps, args.steps):
        runs[steps] = run_whole(impl, args, steps, buffer)
    (t1, _), (t2, res) = runs[args.short_steps], runs[args.steps]
    out = {
        "steps_per_s": two_run_rate((args.short_steps, t1), (args.steps, t2)),
        "peak_rss_mib": max(r["peak_rss_mib"] for _, r in runs.values()),
        "seconds": [t1, t2],
    }
    if "steps_per_s" in res:  # a td3_rl or in-process row also timed itself
        out["in_process_steps_per_s"] = res["steps_per_s"]
    return out


# ------------------------------------------------------------------- CPU
def cpu_description(cpuinfo: str | None = None, lscpu: str | None = None) -> str:
    r"""The CPU's model, logical CPUs, and whether AVX2, AVX-512F and AMX are present.

    Read from ``/proc/cpuinfo`` (or ``cpuinfo``), else from ``lscpu``'s output (or ``lscpu``).

    Example:
        >>> cpu_description("processor\t: 0\nmodel name\t: AMD EPYC\nflags\t\t: fpu avx2 fma\n")
        'AMD EPYC, 1 logical CPU(s); AVX2 yes, AVX-512F no, AMX no'
    """
    model, flags, n = None, set(), 0
    if cpuinfo is None and lscpu is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            try:
                lscpu = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
            except (OSError, subprocess.SubprocessError):
                lscpu = ""
    for line in (cpuinfo or "").splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "processor":
            n += 1
        elif key == "model name" and model is None:
            model = value.strip()
        elif key == "flags" and not flags:
            flags = set(value.split())
    for line in (lscpu or "").splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "Model name" and model is None:
            model = value.strip()
        elif key == "Flags" and not flags:
            flags = set(value.split())
        elif key == "CPU(s)" and not n:
            n = int(value.strip() or 0)
    n = n or os.cpu_count() or 0

    def has(present: bool) -> str:
        return "yes" if present else "no"

    amx = any(f.startswith("amx") for f in flags)
    return (
        f"{model or 'unknown CPU'}, {n} logical CPU(s); "
        f"AVX2 {has('avx2' in flags)}, AVX-512F {has('avx512f' in flags)}, AMX {has(amx)}"
    )


IMPLS = ("td3_rl", *RUNNERS, *PEERS, *(name for name in TD3_RL_ROWS if name != "td3_rl"))
DEFAULT_IMPLS = (
    "td3_rl",
    "sb3",
    "torchrl",
    "plain",
)  # the others on request (--only, --internals): bf16 is not an fp32 figure


def _choose_mkl_kernels(impl: str) -> str | None:
    """Before torch loads in a child: MKL's kernels as ``td3-rl`` picks them for the td3_rl rows
    (``td3_rl._fast.mkl_kernels``), MKL's own for ``td3_rl_mkl_own``, the AVX2 kernels for
    ``sb3_avx2``; the other peers run as they ship. Returns the status, None where untouched."""
    from td3_rl._fast.mkl_kernels import ENV, use_avx2_kernels

    if impl == "td3_rl_mkl_own":
        os.environ[ENV] = "off"
    if impl in TD3_RL_ROWS or impl == "sb3_avx2":
        return use_avx2_kernels()
    return None


def _child(args: argparse.Namespace) -> None:
    kernels = _choose_mkl_kernels(args.child)
    import torch

    torch.set_num_threads(2)
    torch.manual_seed(0)
    if args.child in TD3_RL_ROWS:
        out = run_td3_rl(args.random, args.steps, args.buffer, args.frames_per_batch, variant=args.child)
    else:
        out = RUNNERS[args.child](args.random, args.steps, args.buffer, args.frames_per_batch)
    if kernels is not None:
        out["mkl_kernels"] = kernels
    print("RESULT " + json.dumps(out), flush=True)


def child_result(cmd: list[str], what: str, env: dict[str, str] | None = None) -> dict:
    """Run a measurement subprocess (in ``env``, else this process's environment) and return
    the JSON of its ``RESULT`` line."""
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[len("RESULT ") :])
    raise RuntimeError(f"{what} failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}")


def child_command(
    impl: str, args: argparse.Namespace, buffer: int | None = None, steps: int | None = None
) -> list[str]:
    return [
        sys.executable,
        __file__,
        "--child",
        impl,
        "--random",
        str(args.random),
        "--steps",
        str(steps or args.steps),
        "--buffer",
        str(buffer or args.buffer),
        "--frames-per-batch",
        str(args.frames_per_batch),
    ]


def measure(impl: str, args: argparse.Namespace, buffer: int | None = None) -> dict:
    return child_result(child_command(impl, args, buffer), impl)


def what_internals_buy(rates: dict[str, list[float]]) -> list[dict[str, Any]]:
    """Each internal's training-level figure from steps/s per repeat of ``td3_rl`` and its rows.

    ``buys`` is steps/s with the internal over steps/s without it: the median of the
    per-repeat ratios (rows measured back to back), and ``buys_of_medians`` the
    ratio of the medians.

    Example:
        >>> rows = what_internals_buy({"td3_rl": [100.0, 110.0], "td3_rl_without_lean_adam": [95.0, 100.0],
        ...                            "td3_rl_without_flush": [99.0, 109.0]})
        >>> [(r["internal"], round(r["buys"], 3), r["keep"]) for r in rows]
        [('LeanAdam', 1.076, True), ('subnormal flushing', 1.01, False)]
    """
    ref = rates["td3_rl"]
    out = []
    for name, row_rates in rates.items():
        variant = TD3_RL_ROWS.get(name)
        if name == "td3_rl" or variant is None or variant.internal is None:
            continue
        with_, without = ref, row_rates  # every row switches its internal off
        buys = statistics.median(a / b for a, b in zip(with_, without))
        out.append(
            {
                "internal": variant.internal,
                "row": name,
                "without": variant.what,
                "buys": buys,
                "buys_of_medians": statistics.median(with_) / statistics.median(without),
                "keep": buys >= KEEP_AT,
            }
        )
    return out


def _print_internals(rates: dict[str, list[float]]) -> None:
    print()
    print(
        f"What each speed internal buys a training run: steps/s with it / steps/s without it "
        f"(median of per-repeat ratios; it pays its place at >= {KEEP_AT:.2f})"
    )
    print("| internal | row | without it | with / without | ratio of medians | >= 2%? |")
    print("|---|---|---|---:|---:|---|")
    for r in what_internals_buy(rates):
        print(
            f"| {r['internal']} | {r['row']} | {r['without']} | {r['buys']:.3f} | {r['buys_of_medians']:.3f} | "
            f"{'yes' if r['keep'] else 'no'} |"
        )
    fused, manual = rates.get("td3_rl_without_fused_program"), rates.get("td3_rl_without_manual_grads")
    if fused and manual:  # both rows run autograd: their ratio is the fused program on its own
        alone = statistics.median(a / b for a, b in zip(manual, fused))
        print(f"fused program alone (both on autograd): without_manual_grads / without_fused_program = {alone:.3f}")


def _version(dist: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return "not installed"


def main(argv: list[str] | None = None) -> dict[tuple[str, int], float] | None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--random", type=int, default=1000, help="untimed uniform-random warm-up steps (default 1000)")
    p.add_argument("--steps", type=int, default=2000, help="timed training steps per measurement (default 2000)")
    p.add_argument("--buffer", type=int, default=1_000_000, help="replay capacity (default 1M)")
    p.add_argument(
        "--frames-per-batch", type=int, default=50, help="collection batch of the TorchRL-based loops (default 50)"
    )
    p.add_argument("--repeats", type=int, default=3, help="alternating repeats; medians reported (default 3)")
    p.add_argument(
        "--method",
        choices=("in-process", "two-run"),
        help="in-process: timed inside the child over the training steps; two-run: the difference of two whole "
        "processes, --random + --short-steps and --random + --steps (default: two-run when cleanrl or leanrl is a "
        "row, else in-process)",
    )
    p.add_argument(
        "--short-steps",
        type=int,
        default=500,
        help="training steps of the shorter run with --method two-run (default 500)",
    )
    p.add_argument(
        "--peers",
        type=Path,
        help="folder with the peers' scripts at their repository paths (default: $TD3_RL_PEERS, else peers/ at the "
        "repository root)",
    )
    rows = p.add_mutually_exclusive_group()
    rows.add_argument(
        "--only",
        nargs="+",
        choices=IMPLS,
        default=list(DEFAULT_IMPLS),
        help="implementations to run (default: the four fp32 ones; add td3_rl_bf16 for config matmul_dtype='bfloat16', "
        "td3_rl_compile for TD3Loss.compile_losses(), td3_rl_no_flush for flush_denormal=False, "
        "td3_rl_autograd for manual_grads=False, or any td3_rl_without_* internals row)",
    )
    rows.add_argument(
        "--internals",
        action="store_true",
        help="td3_rl and every internals row (" + ", ".join(INTERNAL_ROWS) + "), then what each internal buys",
    )
    rows.add_argument("--buffer-sweep", action="store_true", help="td3_rl at buffer 10k vs 1M instead")
    p.add_argument("--child", choices=IMPLS, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        return _child(args)

    if args.buffer_sweep:
        variants = [("td3_rl", 10_000), ("td3_rl", 1_000_000)]
    elif args.internals:
        variants = [(impl, args.buffer) for impl in ("td3_rl", *INTERNAL_ROWS)]
    else:
        variants = [(impl, args.buffer) for impl in dict.fromkeys(args.only)]
    args.peers = (args.peers or default_peers_dir()).resolve()  # the peers run in a temporary working folder
    two_run = (args.method or ("two-run" if any(impl in PEERS for impl, _ in variants) else "in-process")) == "two-run"
    if not two_run and any(impl in PEERS for impl, _ in variants):
        p.error("the cleanrl and leanrl rows are measured with --method two-run (whole processes)")
    shortest = min(args.steps, args.short_steps) if two_run else args.steps
    if shortest < 2 * args.frames_per_batch and any(impl in TD3_RL_ROWS for impl, _ in variants):
        # td3_rl's rate is timed from the first training batch to the last: two at least.
        p.error(
            f"--steps (and --short-steps) must be at least 2 x --frames-per-batch ({2 * args.frames_per_batch}) "
            "for the td3_rl rows"
        )
    if two_run and args.short_steps >= args.steps:
        p.error("--short-steps must be less than --steps")
    how = (
        f"each rate the difference of two whole processes, {args.random} + {args.short_steps} and "
        f"{args.random} + {args.steps} steps: (steps - short steps) / (t_long - t_short)"
        if two_run
        else f"each rate timed inside its process over {args.steps} training steps after {args.random} random ones"
    )
    print(f"CPU: {cpu_description()}; torch {_version('torch')}, 2 threads", flush=True)
    print(f"Measured: {how}", flush=True)
    for impl, _ in list(variants):
        why = peer_missing(impl, args.peers) if impl in PEERS else None
        if why:
            print("  " + why, flush=True)
            variants = [v for v in variants if v[0] != impl]
    if not variants:
        return None
    width = max(len(impl) for impl, _ in variants)
    results: dict[tuple[str, int], list[dict]] = {v: [] for v in variants}
    for r in range(args.repeats):
        order = variants[r % len(variants) :] + variants[: r % len(variants)]
        for impl, buf in order:
            res = measure_two_run(impl, args, buf, long_first=r % 2 == 1) if two_run else measure(impl, args, buf)
            results[(impl, buf)].append(res)
            extra = f", storage {res['buffer_mib']:.0f} MiB" if "buffer_mib" in res else ""
            if two_run:
                extra += f", runs {res['seconds'][0]:.1f} s and {res['seconds'][1]:.1f} s"
                if "in_process_steps_per_s" in res:
                    extra += f", in-process {res['in_process_steps_per_s']:.1f} steps/s"
            print(
                f"  repeat {r + 1}: {impl:{width}s} buffer {buf:>9,d}: {res['steps_per_s']:7.1f} steps/s, peak RSS {res['peak_rss_mib']:.0f} MiB{extra}",
                flush=True,
            )
    med = {v: statistics.median(x["steps_per_s"] for x in rs) for v, rs in results.items()}
    rss = {v: max(x["peak_rss_mib"] for x in rs) for v, rs in results.items()}
    ref = ("td3_rl", args.buffer) if ("td3_rl", args.buffer) in results else next(iter(results))

    # The VM's speed drifts within a run; a ratio inside one repeat (all rows back to back)
    # cancels most of it, so the median of those is printed next to the ratio of medians.
    def per_repeat_ratio(v: tuple[str, int], key: str = "steps_per_s") -> float:
        return statistics.median(a[key] / b[key] for a, b in zip(results[ref], results[v]))

    per_repeat = {v: per_repeat_ratio(v) for v in results}
    print()
    steps = (
        f"{args.random} random + {args.short_steps} / {args.steps} steps"
        if two_run
        else (f"{args.random} random + {args.steps} timed steps")
    )
    print(
        f"{TASK_ID}, hidden {HIDDEN}, batch {BATCH}, UTD 1, CPU, 2 threads; {steps}; median of {args.repeats}; "
        f"{'two-run difference of whole processes' if two_run else 'timed in the process'}"
    )
    print(f"CPU: {cpu_description()}")
    in_proc = {
        v: statistics.median(x["in_process_steps_per_s"] for x in rs)
        for v, rs in results.items()
        if all("in_process_steps_per_s" in x for x in rs)
    }
    extra_head, extra_rule = (" in-process steps/s (long run) |", "---:|") if two_run else ("", "")
    print(
        f"| implementation | buffer | env steps/s | peak RSS (MiB) | {ref[0]} / this | same, median of per-repeat ratios |"
        + extra_head
    )
    print("|---|---:|---:|---:|---:|---:|" + extra_rule)
    for (impl, buf), v in med.items():
        extra = (f" {in_proc[(impl, buf)]:.1f} |" if (impl, buf) in in_proc else " - |") if two_run else ""
        print(
            f"| {impl} | {buf:,d} | {v:.1f} | {rss[(impl, buf)]:.0f} | {med[ref] / v:.2f} | {per_repeat[(impl, buf)]:.2f} |"
            + extra
        )
    pairing = [(impl, buf) for impl, buf in med if impl in ("sb3", *PEERS) and ref[0] == "td3_rl"]
    if pairing:
        print(
            "Pairing: "
            + ", ".join(f"{ref[0]} / {impl} = {med[ref] / med[(impl, buf)]:.2f}" for impl, buf in pairing)
            + " (ratio of medians)"
        )
    in_pairing = [v for v in pairing if v in in_proc and ref in in_proc]
    if in_pairing:
        print(
            "Pairing, in-process rates (peers timed after their first "
            f"{args.short_steps} training steps): "
            + ", ".join(
                f"{ref[0]} / {v[0]} = {in_proc[ref] / in_proc[v]:.2f} (per repeat {per_repeat_ratio(v, 'in_process_steps_per_s'):.2f})"
                for v in in_pairing
            )
            + " (ratio of medians, median of per-repeat ratios)"
        )
    if args.internals:
        _print_internals({impl: [x["steps_per_s"] for x in rs] for (impl, _), rs in results.items()})
    return med


if __name__ == "__main__":
    main()
