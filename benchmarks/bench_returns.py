"""Learning curves of td3_rl against Stable-Baselines3 TD3, side by side.

Same task, seeds, budget and hyperparameters on both sides; the same evaluation
protocol: every ``--eval-every`` steps (and at the end), ``--eval-episodes``
deterministic episodes on a separate env, reseeded with ``seed + 10000`` before
each evaluation (one seeded reset, then one plain reset per episode: what
``td3_rl.trainers.evaluate.evaluate_policy`` does through TorchRL's ``set_seed``).

| setting | value |
|---|---|
| hidden layers | ``--hidden`` (400 300, paper) |
| Adam lr, actor and critics | ``--lr`` (1e-3, paper) |
| batch | ``--batch-size`` (100, paper) |
| random start steps | ``--init-random-steps`` (the task's recipe value); SB3 ``learning_starts`` |
| γ, τ, σ, c, d, exploration | 0.99, 0.005, 0.2, 0.5, 2, N(0, 0.1) (fixed) |
| updates | 1 per env step (SB3: ``train_freq=1, gradient_steps=1``) |

What may stay different: td3_rl runs its recipe's cadence (``--frames-per-batch``,
default 50: 50 env steps, then 50 updates; updates start with the last random
batch), SB3 updates after every step once ``learning_starts`` steps are
collected. ``--frames-per-batch 1`` gives td3_rl SB3's cadence too. And SB3 adds
its exploration noise to the warm-up's uniform actions as well (then clips them);
td3_rl's warm-up actions are uniform, as in the paper. The update itself and the
stored transitions are SB3's exactly (``tests/test_sb3_parity.py``).

Outputs under ``--out`` (default ``runs/bench_returns/<task>``)::

    ours/            a td3_rl sweep (sweep.json, seed<k>/ run folders)
    sb3/seed<k>/     config.json, evaluations.csv (step,mean_return,std_return),
                     model.zip, replay_buffer.pkl, state.json, stdout.log
    curves.png       mean ± std across seeds of both libraries

Re-running continues: finished runs are skipped, new seeds are added, a larger
``--steps`` extends finished runs (td3_rl resumes its checkpoint; SB3 loads its
model and replay buffer). On Ctrl-C both sides save where they are and a re-run
continues them; a crashed td3_rl run resumes from its last periodic checkpoint,
a crashed SB3 run starts again.

Run::

    .venv/bin/python benchmarks/bench_returns.py --task hopper --seeds 0 1 2 --steps 1e6
    .venv/bin/python benchmarks/bench_returns.py --task hopper --seeds 0 1 2 3 4 --steps 1e6  # 2 more seeds
    .venv/bin/python benchmarks/bench_returns.py --task hopper --only sb3 --workers 1
"""

from __future__ import annotations

import argparse
import csv
import importlib.util
import json
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from td3_rl.cli.options import parse_int
from td3_rl.cli.pool import Job, run_jobs
from td3_rl.cli.results import Curve, draw_group, load_curves, markdown_table, summarize
from td3_rl.cli.sweep import Sweep, SweepError, clear_run_dir, cpu_count, sweep_lock
from td3_rl.trainers.config import TD3Config

# The paper's values, both sides (not options: changing them is another benchmark).
FIXED = {
    "gamma": 0.99,
    "tau": 0.005,
    "policy_noise": 0.2,
    "noise_clip": 0.5,
    "policy_delay": 2,
    "exploration_noise": 0.1,
    "num_critics": 2,
}
EVAL_SEED_OFFSET = 10_000  # as td3_rl.trainers.training
LIBRARIES = ("ours", "sb3")
LABELS = {"ours": "td3_rl", "sb3": "SB3"}
# config.json fields of an SB3 run that may differ between invocations
SB3_NOT_IDENTITY = ("seed", "total_steps", "threads", "sb3_version")


# --------------------------------------------------------------------------- settings
def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument("--task", default="hopper", help="Task name or gymnasium id.")
    p.add_argument("--seeds", type=parse_int, nargs="+", default=[0, 1, 2], metavar="N")
    p.add_argument("--steps", type=parse_int, default=1_000_000, metavar="N", help="Env steps per run.")
    p.add_argument("--out", type=Path, help="Output folder (default: runs/bench_returns/<task>).")
    p.add_argument("--workers", type=parse_int, metavar="N", help="Runs at a time (default: min(runs to do, CPUs)).")
    p.add_argument("--threads", type=parse_int, metavar="N", help="Torch threads per run (default: CPUs // workers).")
    p.add_argument("--only", choices=LIBRARIES, help="Run one library only (tables show what exists).")
    p.add_argument("--hidden", type=parse_int, nargs="+", default=[400, 300], metavar="N")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--batch-size", type=parse_int, default=100)
    p.add_argument("--init-random-steps", type=parse_int, metavar="N", help="Default: the task's recipe value.")
    p.add_argument("--buffer-size", type=parse_int, default=1_000_000)
    p.add_argument(
        "--frames-per-batch",
        type=parse_int,
        metavar="N",
        help="td3_rl only: env steps between rounds of updates (default: the recipe's, 50; 1 = SB3's cadence).",
    )
    p.add_argument("--eval-every", type=parse_int, default=5_000)
    p.add_argument("--eval-episodes", type=parse_int, default=10)
    p.add_argument("--checkpoint-every", type=parse_int, default=50_000, help="td3_rl checkpoints (resume points).")
    p.add_argument(
        "--save-buffers",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="Keep both replay buffers with the runs, so that a larger --steps continues them exactly.",
    )
    p.add_argument("--last", type=parse_int, default=10, help="Evaluations per seed in the last-N metric.")
    p.add_argument("--progress-every", type=float, default=60.0, metavar="SECONDS")
    p.add_argument("--sb3-worker", type=Path, help=argparse.SUPPRESS)  # internal: one SB3 run
    args = p.parse_args(argv)
    if args.init_random_steps is None:
        args.init_random_steps = TD3Config.for_task(args.task).init_random_steps
    if args.out is None:
        args.out = Path("runs") / "bench_returns" / args.task
    return args


def shared_settings(args: argparse.Namespace) -> dict[str, Any]:
    """The hyperparameters and protocol both libraries get."""
    return {
        "hidden_sizes": list(args.hidden),
        "lr": args.lr,
        "batch_size": args.batch_size,
        "init_random_steps": args.init_random_steps,
        "buffer_size": args.buffer_size,
        "eval_every": args.eval_every,
        "eval_episodes": args.eval_episodes,
        "save_buffer": args.save_buffers,
        **FIXED,
    }


def ours_sweep(args: argparse.Namespace) -> Sweep:
    """The td3_rl side: a sweep with the shared settings in ``<out>/ours``."""
    s = shared_settings(args)
    lr, hidden = s.pop("lr"), tuple(s.pop("hidden_sizes"))
    overrides = {
        **s,
        "hidden_sizes": hidden,
        "lr_actor": lr,
        "lr_critic": lr,
        "total_steps": args.steps,
        "checkpoint_every": args.checkpoint_every,
    }
    if args.frames_per_batch is not None:
        overrides["frames_per_batch"] = args.frames_per_batch
    return Sweep(args.task, list(args.seeds), overrides=overrides, sweep_dir=args.out / "ours")


# --------------------------------------------------------------------------- SB3 side
def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _write_json(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)


def _sb3_done(run_dir: Path) -> int:
    """Env steps of the run's last completed ``learn`` (0: none)."""
    state = _read_json(run_dir / "state.json") or {}
    return int(state.get("step", 0)) if (run_dir / "model.zip").is_file() else 0


def sb3_jobs(args: argparse.Namespace, threads: int) -> list[Job]:
    """One job per seed; refuses a run folder made with other settings."""
    settings = {"library": "stable-baselines3", "task": args.task, **shared_settings(args)}
    jobs = []
    for seed in args.seeds:
        run_dir = args.out / "sb3" / f"seed{seed}"
        saved = _read_json(run_dir / "config.json")
        if saved is not None:
            diffs = [
                f"{k}: saved {saved.get(k)!r}, given {settings.get(k)!r}"
                for k in sorted(set(saved) | set(settings))
                if k not in SB3_NOT_IDENTITY and saved.get(k) != settings.get(k)
            ]
            if diffs:
                raise SweepError(f"{run_dir} was run with other settings ({'; '.join(diffs)}); use another --out")
        done = _sb3_done(run_dir)
        config = {**settings, "seed": seed, "total_steps": args.steps, "threads": threads}

        def finished(d: Path = run_dir) -> bool:
            return _sb3_done(d) >= args.steps

        if done >= args.steps:
            argv, status, before = None, f"finished ({done}/{args.steps} steps), skipped", None
        else:
            if done:
                status = f"continuing from step {done} to {args.steps}"
                config["threads"] = (saved or {}).get("threads", threads)

                def before(d: Path = run_dir, c: dict = config) -> None:
                    _write_json(d / "config.json", c)
            else:
                stale = run_dir.is_dir() and any(p.name != "stdout.log" for p in run_dir.iterdir())
                status = "restarting (it stopped without saving)" if stale else "starting"

                def before(d: Path = run_dir, c: dict = config) -> None:
                    clear_run_dir(d)
                    d.mkdir(parents=True, exist_ok=True)
                    _write_json(d / "config.json", c)

            argv = [sys.executable, str(Path(__file__).resolve()), "--sb3-worker", str(run_dir)]
        n = str(config["threads"])
        jobs.append(
            Job(
                f"sb3 seed {seed}",
                run_dir,
                args.steps,
                argv,
                status,
                finished,
                before,
                env={"OMP_NUM_THREADS": n, "MKL_NUM_THREADS": n},
            )
        )
    return jobs


def evaluate_gym(
    predict: Callable[[np.ndarray], np.ndarray], env: Any, episodes: int, seed: int, max_steps: int = 100_000
) -> tuple[float, float]:
    """Mean and (population) std of the returns of ``episodes`` episodes of a gymnasium env.

    The env gets one reset with ``seed``, then one plain reset per episode, which
    gives the start states ``td3_rl.trainers.evaluate.evaluate_policy(..., seed=seed)`` sees.

    Example:
        >>> import gymnasium as gym
        >>> env = gym.make("Pendulum-v1")
        >>> zero = lambda obs: np.zeros(1)
        >>> evaluate_gym(zero, env, 2, seed=10_000) == evaluate_gym(zero, env, 2, seed=10_000)  # reseeded
        True
    """
    env.reset(seed=int(seed))
    returns = []
    for _ in range(episodes):
        obs, _ = env.reset()
        total, done, steps = 0.0, False, 0
        while not done and steps < max_steps:
            obs, reward, terminated, truncated, _ = env.step(predict(obs))
            total, steps, done = total + float(reward), steps + 1, terminated or truncated
        returns.append(total)
    arr = np.asarray(returns)
    return float(arr.mean()), float(arr.std())


def _append_row(path: Path, row: dict[str, float]) -> None:
    new = not path.exists()
    with open(path, "a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=("step", "mean_return", "std_return"))
        if new:
            writer.writeheader()
        writer.writerow(row)


def _truncate_rows(path: Path, max_step: int) -> list[dict[str, str]]:
    """Drop evaluations after ``max_step`` (logged by an attempt that did not finish); return the rest."""
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(float(r["step"])) <= max_step]
    path.unlink()
    for row in rows:
        _append_row(path, row)
    return rows


def run_sb3(run_dir: Path) -> None:
    """One SB3 TD3 run as ``run_dir/config.json`` says (the ``--sb3-worker`` process)."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import TD3
    from stable_baselines3 import __version__ as sb3_version
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.noise import NormalActionNoise

    from td3_rl.envs.tasks import resolve_env_id

    c = json.loads((run_dir / "config.json").read_text())
    torch.set_num_threads(int(c["threads"]))
    env_id = resolve_env_id(c["task"])  # registers the PyBullet tasks
    env = gym.make(env_id, disable_env_checker=True)
    eval_env = gym.make(env_id, disable_env_checker=True)
    evals = run_dir / "evaluations.csv"
    done = _sb3_done(run_dir)
    kept = _truncate_rows(evals, done)
    n_act = env.action_space.shape[0]
    # SB3 adds this noise to actions in [-1, 1] (before unscaling): units of the half-range, as td3_rl.
    noise = NormalActionNoise(np.zeros(n_act), c["exploration_noise"] * np.ones(n_act))
    if done:
        model = TD3.load(run_dir / "model.zip", env=env, device="cpu")
        model.action_noise = noise
        if (run_dir / "replay_buffer.pkl").is_file():
            model.load_replay_buffer(run_dir / "replay_buffer.pkl")
        else:
            print(f"no replay buffer saved: continuing from step {done} with an empty buffer")
        model.set_random_seed(int(c["seed"]) + done)
    else:
        model = TD3(
            "MlpPolicy",
            env,
            learning_rate=c["lr"],
            buffer_size=c["buffer_size"],
            learning_starts=c["init_random_steps"],
            batch_size=c["batch_size"],
            tau=c["tau"],
            gamma=c["gamma"],
            train_freq=1,
            gradient_steps=1,
            action_noise=noise,
            policy_delay=c["policy_delay"],
            target_policy_noise=c["policy_noise"],
            target_noise_clip=c["noise_clip"],
            policy_kwargs={"net_arch": list(c["hidden_sizes"]), "n_critics": c["num_critics"]},
            device="cpu",
            seed=int(c["seed"]),
            verbose=0,
        )

    class Evaluate(BaseCallback):
        """Evaluate once every update of steps <= t is done (rollout start, training end).

        ``last`` is the last *evaluated* step: a run stopped on an evaluation step
        before evaluating gets that evaluation first thing when it continues.
        """

        last = int(float(kept[-1]["step"])) if kept else 0

        def evaluate(self) -> None:
            t = self.model.num_timesteps
            mean, std = evaluate_gym(
                lambda obs: self.model.predict(obs, deterministic=True)[0],
                eval_env,
                int(c["eval_episodes"]),
                int(c["seed"]) + EVAL_SEED_OFFSET,
            )
            _append_row(evals, {"step": t, "mean_return": mean, "std_return": std})
            self.last = t

        def _on_rollout_start(self) -> None:
            t, every = self.model.num_timesteps, int(c["eval_every"])
            if every > 0 and t > self.last and t // every > self.last // every:
                self.evaluate()

        def _on_training_end(self) -> None:
            if self.model.num_timesteps != self.last:
                self.evaluate()

        def _on_step(self) -> bool:
            return True

    def save() -> None:  # state.json last: it marks model (and buffer) as complete
        model.save(run_dir / "model.zip")
        if c["save_buffer"]:
            model.save_replay_buffer(run_dir / "replay_buffer.pkl")
        _write_json(run_dir / "state.json", {"step": int(model.num_timesteps), "sb3_version": sb3_version})

    try:
        model.learn(total_timesteps=int(c["total_steps"]) - done, callback=Evaluate(), reset_num_timesteps=not done)
    except KeyboardInterrupt:  # the pool's Ctrl-C: keep what was learned; a re-run continues it
        save()
        print(f"interrupted at step {model.num_timesteps}; saved model and state")
        raise SystemExit(130) from None
    save()
    print(f"{c['task']} SB3 seed {c['seed']}: {model.num_timesteps} steps")


# --------------------------------------------------------------------------- report
def _summaries(out: Path, last: int) -> dict[str, dict[str, dict[str, Any]]]:
    """library -> task -> results.summarize row (libraries without runs are left out)."""
    found = {}
    for lib in LIBRARIES:
        try:
            found[lib] = {r["task"]: r for r in summarize([out / lib], key="task", last=last)}
        except (FileNotFoundError, ValueError):
            continue
    return found


def comparison_table(out: Path, last: int = 10) -> str:
    """Table 1 and last-N metrics of both libraries, side by side (one row per task)."""
    found = _summaries(out, last)
    tasks = list(dict.fromkeys(t for rows in found.values() for t in rows))
    rows = []
    for task in tasks:
        row: dict[str, Any] = {"task": task}
        per = {lib: found.get(lib, {}).get(task) for lib in LIBRARIES}
        row["seeds"] = "/".join(str(r["runs"]) if r else "-" for r in per.values())
        row["steps"] = "/".join(str(r["steps"]) if r else "-" for r in per.values())
        for lib, r in per.items():
            if r:
                row.update({f"{lib}_{k}": r[k] for k in ("max_mean", "max_std", "last_mean", "last_std")})
        rows.append(row)
    columns = [("task", "task"), ("seeds td3_rl/SB3", "seeds"), ("steps td3_rl/SB3", "steps")]
    columns += [
        (f"max avg return (Table 1), {LABELS[lib]}", (f"{lib}_max_mean", f"{lib}_max_std")) for lib in LIBRARIES
    ]
    columns += [
        (f"last-{last} avg return, {LABELS[lib]}", (f"{lib}_last_mean", f"{lib}_last_std")) for lib in LIBRARIES
    ]
    return markdown_table(rows, columns)


def plot_comparison(out: Path, png: Path) -> Path | None:
    """Both libraries' curves, mean ± std across seeds, one panel per task; ``None`` without runs."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    curves: dict[str, dict[str, list[Curve]]] = {}
    for lib in LIBRARIES:
        try:
            for task, group in load_curves([out / lib], key="task").items():
                curves.setdefault(task, {})[lib] = group
        except FileNotFoundError:
            continue
    if not curves:
        return None
    fig = Figure(figsize=(5.5 * len(curves), 3.8), layout="constrained")
    FigureCanvasAgg(fig)
    for ax, (task, groups) in zip(fig.subplots(1, len(curves), squeeze=False)[0], curves.items()):
        for color, (lib, group) in zip(("C0", "C1"), groups.items()):
            seeds = f"{len(group)} seed{'s' if len(group) != 1 else ''}"
            draw_group(ax, group, color=color, label=f"{LABELS[lib]} ({seeds})")
        ax.set(title=task, xlabel="environment steps", ylabel="evaluation return (mean ± std across seeds)")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize="small")
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    return png


# --------------------------------------------------------------------------- main
def _interleave(*lists: list[Job]) -> list[Job]:
    return [job for group in zip(*lists) for job in group] if all(lists) else [j for js in lists for j in js]


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    if args.sb3_worker is not None:
        run_sb3(args.sb3_worker)
        return 0
    libs = [args.only] if args.only else list(LIBRARIES)
    try:
        if "sb3" in libs and importlib.util.find_spec("stable_baselines3") is None:
            raise SweepError("stable-baselines3 is not installed: pip install '.[bench]' (or --only ours)")
        sweep = ours_sweep(args) if "ours" in libs else None
        with sweep_lock(args.out):
            if sweep:
                sweep.record()  # refuses an ours/ folder of other settings

            # Threads depend on the worker count, which depends on the runs left to do.
            def plan(threads: int) -> list[Job]:
                ours = sweep.jobs(threads) if sweep else []
                return _interleave(ours, sb3_jobs(args, threads) if "sb3" in libs else [])

            todo = sum(job.argv is not None for job in plan(1))
            workers = args.workers or max(1, min(todo, cpu_count()))
            threads = args.threads or max(1, cpu_count() // workers)
            jobs = plan(threads)
            print(
                f"bench_returns {args.out}: {args.task}, seeds {args.seeds}, {args.steps} steps, "
                f"{', '.join(LABELS[lib] for lib in libs)}; {workers} run(s) at a time, {threads} thread(s) each"
            )
            codes = run_jobs(jobs, workers, progress_every=args.progress_every)
    except SweepError as err:
        print(f"bench_returns: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as err:  # the runs saved where they were (see run_jobs)
        print(f"bench_returns: {err or 'interrupted'}", file=sys.stderr)
        return 130
    print(comparison_table(args.out, args.last))
    png = plot_comparison(args.out, args.out / "curves.png")
    if png:
        print(f"curves: {png}")
    failed = [name for name, code in codes.items() if code not in (None, 0)]
    if failed:
        print(f"failed: {', '.join(failed)} (see their stdout.log); re-run the same command to retry")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
