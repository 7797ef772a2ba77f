"""Seed sweeps: one task, several seeds, parallel processes, resumable.

``td3-rl sweep --task hopper --seeds 0 1 2 [--workers 2] [--ablation no_cdq] [train options]``
runs every seed as its own ``python -m td3_rl.cli train`` process, ``--workers``
at a time, into one sweep folder::

    runs/sweeps/<task>[-<ablation>]/
        sweep.json          task, ablation, seeds, the options given, the shared config
        seed<k>/            an ordinary run folder (config.json, evaluations.csv,
            stdout.log      checkpoints/, logs/) plus the child's output

Re-running the same command continues where the sweep stopped: a run whose
newest checkpoint reached ``total_steps`` is skipped, a run with an older
checkpoint is resumed (``train --resume``), a run that never wrote a checkpoint
starts again in a cleared folder. Another task, ablation or setting in the same
sweep folder is refused; a larger ``--total-steps`` extends every run, and more
seeds join the sweep. The process pool is :mod:`td3_rl.cli.pool`; ``--backend ray``
runs the same commands into the same folders as Ray Tune trials, on this machine
or a cluster (:mod:`td3_rl.cli.ray_sweep`).

Example:
    >>> sweep = Sweep("hopper", [0, 1], ablation="no_cdq", overrides={"total_steps": 2000})
    >>> sweep.sweep_dir.as_posix(), sweep.run_dir(1).as_posix()
    ('runs/sweeps/hopper-no_cdq', 'runs/sweeps/hopper-no_cdq/seed1')
    >>> cfg = sweep.config(1, threads=1)
    >>> cfg.num_critics, cfg.init_random_steps, cfg.total_steps, cfg.seed
    (1, 1000, 2000, 1)
    >>> config_to_args(cfg)[:6]
    ['--task', 'hopper', '--seed', '1', '--total-steps', '2000']
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import os
import shutil
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from td3_rl.cli.pool import LOG_FILE, Job, checkpoint_step, run_jobs
from td3_rl.errors import TD3RLError
from td3_rl.run_folder.atomic import write_json_atomic
from td3_rl.run_folder.lock import RunLock, RunLockedError
from td3_rl.trainers.config import TD3Config

__all__ = [
    "ABLATIONS",
    "SweepError",
    "Sweep",
    "config_to_args",
    "cpu_count",
    "clear_run_dir",
    "sweep_lock",
    "group_key",
    "table_columns",
    "add_sweep_arguments",
    "run_sweep_command",
]

# The paper's ablations (Fujimoto et al., 2018, Table 2) as plain config values.
ABLATIONS: dict[str, dict[str, Any]] = {
    "none": {},
    "no_cdq": {"num_critics": 1},  # one critic: no clipped double-Q
    "no_delay": {"policy_delay": 1},  # actor and targets move every critic step
    "no_smoothing": {"policy_noise": 0.0},  # no target policy smoothing
    "ddpg_style": {"num_critics": 1, "policy_delay": 1, "policy_noise": 0.0},
}
SWEEP_FILE = "sweep.json"
# Fields that do not make runs different experiments: per seed, per machine, or the budget.
NOT_IDENTITY = ("seed", "run_dir", "resume", "progress", "threads", "total_steps")
# Options of `td3-rl train` that a sweep sets itself.
_SWEEP_OWNED = ("seed", "run_dir", "resume")


class SweepError(TD3RLError):
    """A user mistake in a sweep (bad options, a sweep folder of another experiment)."""


def _arg(value: Any) -> list[str]:
    if isinstance(value, tuple):
        return [str(v) for v in value]
    return [repr(value) if isinstance(value, float) else str(value)]


def config_to_args(config: TD3Config) -> list[str]:
    """``td3-rl train`` options that rebuild ``config``: the task, the seed, then every
    field that differs from :class:`TD3Config`'s defaults.

    Example:
        >>> import argparse
        >>> from td3_rl.cli.options import add_config_arguments, config_from_args
        >>> cfg = TD3Config(task="ant", seed=2, tau=0.01, hidden_sizes=(64, 64), progress=False)
        >>> config_to_args(cfg)
        ['--task', 'ant', '--seed', '2', '--hidden-sizes', '64', '64', '--tau', '0.01', '--no-progress']
        >>> parser = argparse.ArgumentParser()
        >>> add_config_arguments(parser, TD3Config())
        >>> config_from_args(parser.parse_args(config_to_args(cfg)), TD3Config()) == cfg
        True
    """
    default = TD3Config()
    args = ["--task", config.task, "--seed", str(config.seed)]
    for f in fields(TD3Config):
        value = getattr(config, f.name)
        if f.name in ("task", "seed") or value == getattr(default, f.name):
            continue
        flag = "--" + f.name.replace("_", "-")
        if isinstance(value, bool):
            args.append(flag if value else "--no-" + flag[2:])
        else:
            args += [flag, *_arg(value)]
    return args


def cpu_count() -> int:
    """CPUs this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


# --------------------------------------------------------------------------- run folders
def clear_run_dir(run_dir: str | Path, keep: Sequence[str] = (LOG_FILE,)) -> None:
    """Empty a run folder except ``keep`` (a run restarted from scratch needs an empty folder)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        return
    for p in run_dir.iterdir():
        if p.name in keep:
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()


@contextlib.contextmanager
def sweep_lock(folder: str | Path) -> Iterator[None]:
    """Hold ``<folder>/.lock`` so that two sweeps never run in one folder at once
    (a :class:`~td3_rl.run_folder.lock.RunLock`; each run folder has its own).

    Raises:
        SweepError: another process holds the lock (the message names its PID).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    lock = RunLock(folder, what="sweep folder")
    try:
        lock.acquire()
    except RunLockedError as err:
        raise SweepError(f"another sweep is running: {err}") from None
    try:
        yield
    finally:
        lock.release()


# --------------------------------------------------------------------------- sweeps
@dataclass
class Sweep:
    """The seeds of one task and one setting, each in ``<sweep_dir>/seed<k>``.

    Attributes:
        task: a task name or gymnasium id.
        seeds: the seeds.
        ablation: a key of :data:`ABLATIONS`.
        overrides: config fields set on top of :meth:`TD3Config.for_task` (not ``seed``,
            ``run_dir``, ``resume``).
        sweep_dir: the sweep folder; default ``runs/sweeps/<task>`` or
            ``runs/sweeps/<task>-<ablation>``.
    """

    task: str
    seeds: list[int]
    ablation: str = "none"
    overrides: dict[str, Any] = field(default_factory=dict)
    sweep_dir: Path | None = None

    def __post_init__(self) -> None:
        if self.ablation not in ABLATIONS:
            raise SweepError(f"unknown ablation {self.ablation!r}: use one of {', '.join(ABLATIONS)}")
        if not self.seeds:
            raise SweepError("give at least one seed")
        if len(set(self.seeds)) != len(self.seeds):
            raise SweepError(f"seeds repeat: {self.seeds}")
        owned = sorted(set(self.overrides) & set(_SWEEP_OWNED))
        if owned:
            raise SweepError(
                f"a sweep sets {', '.join(owned)} itself (use --seeds and --sweep-dir; re-running a sweep resumes it)"
            )
        for key, value in ABLATIONS[self.ablation].items():
            if key in self.overrides and self.overrides[key] != value:
                raise SweepError(
                    f"--ablation {self.ablation} sets {key}={value!r}, but {key}={self.overrides[key]!r} was given"
                )
        name = self.task if self.ablation == "none" else f"{self.task}-{self.ablation}"
        self.sweep_dir = Path(self.sweep_dir) if self.sweep_dir else Path("runs") / "sweeps" / name
        try:
            self.template.validate()
            for seed in self.seeds:
                self.template.replace(seed=seed).validate()
        except ValueError as err:
            raise SweepError(str(err)) from err

    @property
    def template(self) -> TD3Config:
        """The config every seed shares (its own seed and run folder aside)."""
        return TD3Config.for_task(self.task).replace(**self.overrides, **ABLATIONS[self.ablation])

    def run_dir(self, seed: int) -> Path:
        """``<sweep_dir>/seed<seed>``."""
        return self.sweep_dir / f"seed{seed}"

    def config(self, seed: int, threads: int) -> TD3Config:
        """The config of one seed's fresh run (``threads`` unless the options set it)."""
        cfg = self.template.replace(seed=seed, run_dir=str(self.run_dir(seed)), progress=False)
        return cfg if "threads" in self.overrides else cfg.replace(threads=threads)

    def identity(self) -> dict[str, Any]:
        """The shared config without the fields that may change between invocations."""
        return {k: v for k, v in self.template.to_dict().items() if k not in NOT_IDENTITY}

    def record(self) -> None:
        """Check ``sweep.json`` against this sweep, then write it (seeds joined).

        Raises:
            SweepError: the folder holds a sweep of another task, ablation or config.
        """
        path = self.sweep_dir / SWEEP_FILE
        seeds = list(self.seeds)
        if path.is_file():
            try:
                saved = json.loads(path.read_text())
                saved_task, saved_ablation, saved_config = saved["task"], saved["ablation"], saved["config"]
            except (ValueError, KeyError, TypeError) as err:
                raise SweepError(
                    f"{path} is not a sweep file ({err}); move it away or use another --sweep-dir"
                ) from err
            diffs = [f"task: saved {saved_task!r}, given {self.task!r}"] if saved_task != self.task else []
            if saved_ablation != self.ablation:
                diffs.append(f"ablation: saved {saved_ablation!r}, given {self.ablation!r}")
            mine = self.identity()
            # A field added to TD3Config after the sweep was written holds its default there.
            saved_config = {
                k: v for k, v in TD3Config.fill_defaults(saved_config).items() if k in mine or k in saved_config
            }
            diffs += [
                f"{k}: saved {saved_config.get(k)!r}, given {mine.get(k)!r}"
                for k in sorted(set(mine) | set(saved_config))
                if saved_config.get(k) != mine.get(k)
            ]
            if diffs:
                raise SweepError(
                    f"sweep folder {self.sweep_dir} holds another experiment ("
                    + "; ".join(diffs)
                    + "); use the same options or another --sweep-dir"
                )
            seeds = list(saved.get("seeds", [])) + [s for s in seeds if s not in saved.get("seeds", [])]
        self.sweep_dir.mkdir(parents=True, exist_ok=True)
        write_json_atomic(
            path,
            {
                "task": self.task,
                "ablation": self.ablation,
                "seeds": seeds,
                "overrides": {k: list(v) if isinstance(v, tuple) else v for k, v in self.overrides.items()},
                "total_steps": self.template.total_steps,
                "config": self.identity(),
            },
        )

    def jobs(self, threads: int) -> list[Job]:
        """One :class:`Job` per seed, from the state of its run folder (see the module doc)."""
        total = self.template.total_steps
        train = [sys.executable, "-m", "td3_rl.cli", "train"]
        jobs = []
        for seed in self.seeds:
            run_dir = self.run_dir(seed)
            step = checkpoint_step(run_dir)
            finished = functools.partial(_reached, run_dir, total)
            if step is not None and step >= total:
                argv, status, before, job_threads = None, f"finished ({step}/{total} steps), skipped", None, threads
            elif step is not None:
                argv = train + ["--run-dir", str(run_dir), "--resume", "--total-steps", str(total), "--no-progress"]
                status, before = f"resuming from step {step} of {total}", None
                job_threads = _saved_threads(run_dir) or threads  # a resumed run keeps its config
            else:
                cfg = self.config(seed, threads)
                argv, job_threads = train + config_to_args(cfg), cfg.threads or threads
                stale = run_dir.is_dir() and any(p.name != LOG_FILE for p in run_dir.iterdir())
                status = "restarting (it stopped before its first checkpoint)" if stale else "starting"
                before = (lambda d=run_dir: clear_run_dir(d)) if stale else None
            n = str(job_threads)
            jobs.append(
                Job(
                    f"seed {seed}",
                    run_dir,
                    total,
                    argv,
                    status,
                    finished,
                    before,
                    env={"OMP_NUM_THREADS": n, "MKL_NUM_THREADS": n},
                )
            )
        return jobs


def _threads_each(jobs: list[Job], default: int) -> str:
    """The threads the jobs that run will use (``--threads``, a resumed run's own), for the header.

    Example:
        >>> job = lambda n: Job("seed 0", Path("r"), 1, ["train"], "starting", bool, env={"OMP_NUM_THREADS": str(n)})
        >>> _threads_each([job(1), job(1)], 2), _threads_each([job(1), job(2)], 2), _threads_each([], 2)
        ('1', '1-2', '2')
    """
    counts = sorted({int(j.env.get("OMP_NUM_THREADS", default)) for j in jobs if j.argv is not None}) or [default]
    return str(counts[0]) if len(counts) == 1 else f"{counts[0]}-{counts[-1]}"


def _reached(run_dir: Path, total: int) -> bool:
    """Whether the newest checkpoint of ``run_dir`` has ``total`` steps."""
    return (checkpoint_step(run_dir) or 0) >= total


def _saved_threads(run_dir: Path) -> int | None:
    with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
        return int(json.loads((run_dir / "config.json").read_text())["threads"]) or None
    return None


# --------------------------------------------------------------------------- tables
def _sweep_label(curve: Any) -> str:
    """The sweep folder's name for runs inside a sweep, else the task."""
    for folder in (curve.run_dir.parent, curve.run_dir):
        if (folder / SWEEP_FILE).is_file():
            return folder.name
    return curve.task


def group_key(name: str) -> str | Callable[[Any], str]:
    """A ``results.summarize`` key: ``"sweep"`` groups by sweep folder, anything else is a config field.

    Example:
        >>> group_key("task"), callable(group_key("sweep"))
        ('task', True)
    """
    return _sweep_label if name == "sweep" else name


def table_columns(last: int = 10, group: str = "task") -> list[tuple[str, str | tuple[str, str]]]:
    """``results.markdown_table`` columns of ``td3-rl table``.

    Example:
        >>> [h for h, _ in table_columns(5, "sweep")]
        ['sweep', 'seeds', 'steps', 'max avg return (Table 1)', 'step of max', 'last-5 avg return']
    """
    return [
        (group, "task"),
        ("seeds", "runs"),
        ("steps", "steps"),
        ("max avg return (Table 1)", ("max_mean", "max_std")),
        ("step of max", "max_step"),
        (f"last-{last} avg return", ("last_mean", "last_std")),
    ]


# --------------------------------------------------------------------------- command
def add_sweep_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``td3-rl sweep``: its own, then every train option."""
    from td3_rl.cli.options import add_config_arguments, parse_int

    parser.description = (
        "Run several seeds of one task as parallel processes into one sweep folder; "
        "re-run the same command to resume. Defaults are the task's recipe settings "
        "(init_random_steps 1e4 for halfcheetah, ant, humanoid, 1e3 otherwise)."
    )
    parser.add_argument("--seeds", type=parse_int, nargs="+", required=True, metavar="N", help="Seeds to run.")
    parser.add_argument(
        "--workers", type=parse_int, metavar="N", help="Runs at a time (default: min(number of seeds, CPUs))."
    )
    parser.add_argument(
        "--sweep-dir",
        type=Path,
        metavar="DIR",
        help="Sweep folder (default: runs/sweeps/<task>, or runs/sweeps/<task>-<ablation>).",
    )
    parser.add_argument(
        "--ablation",
        choices=tuple(ABLATIONS),
        default="none",
        help="The paper's ablations: no_cdq (num_critics=1), no_delay (policy_delay=1), "
        "no_smoothing (policy_noise=0), ddpg_style (all three). Default: none.",
    )
    parser.add_argument(
        "--progress-every",
        type=float,
        default=30.0,
        metavar="SECONDS",
        help="Seconds between progress lines (default: 30).",
    )
    parser.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="local: a process pool on this machine (the default); ray: one Ray Tune trial per run, "
        "on this machine or a Ray cluster (pip install 'td3_rl[ray]'; docs/ray.md).",
    )
    from td3_rl.cli.ray_sweep import add_ray_arguments  # imports no Ray

    add_ray_arguments(parser)
    add_config_arguments(parser, TD3Config())
    for action in parser._actions:
        if action.dest in _SWEEP_OWNED + ("progress",):  # set by the sweep: hidden, refused
            action.help = argparse.SUPPRESS
        elif action.dest == "task":
            action.required = True
            action.help = action.help.split(" (default:")[0] + " (required)"


def run_sweep_command(args: argparse.Namespace) -> int:
    """Run ``td3-rl sweep``: check and record the sweep, run its jobs, print its table.

    Returns:
        0 when every run finished, 1 otherwise.

    Raises:
        SweepError: a user mistake (nothing was started).
    """
    from td3_rl.cli.options import config_from_args
    from td3_rl.envs.tasks import resolve_env_id

    given = config_from_args(args, TD3Config())
    names = {f.name for f in fields(TD3Config)}
    overrides = {k: getattr(given, k) for k in names - {"task", "progress"} if hasattr(args, k)}
    try:
        resolve_env_id(args.task)
    except (ValueError, ImportError) as err:  # unknown, or its package (MuJoCo, pybullet) missing
        raise SweepError(str(err)) from err
    if not 0 < args.progress_every < float("inf"):  # also refuses NaN
        raise SweepError(f"--progress-every must be a positive number of seconds, got {args.progress_every}")
    sweep = Sweep(args.task, list(args.seeds), ablation=args.ablation, overrides=overrides, sweep_dir=args.sweep_dir)
    from td3_rl.cli import ray_sweep  # imports Ray only for --backend ray

    if getattr(args, "backend", "local") == "ray":
        codes = ray_sweep.run_ray_sweep(sweep, args)
    else:
        ray_sweep.refuse_ray_options(args)
        workers = args.workers if args.workers is not None else min(len(sweep.seeds), cpu_count())
        if workers < 1:
            raise SweepError(f"--workers must be >= 1, got {workers}")
        threads = max(1, cpu_count() // workers)
        with sweep_lock(sweep.sweep_dir):
            sweep.record()
            jobs = sweep.jobs(threads)
            print(
                f"sweep {sweep.sweep_dir}: {args.task}, ablation {sweep.ablation}, seeds {sweep.seeds}, "
                f"{workers} at a time, {_threads_each(jobs, threads)} thread(s) each"
            )
            codes = run_jobs(jobs, workers, progress_every=args.progress_every)
    _print_table(sweep.sweep_dir)
    failed = [name for name, code in codes.items() if code not in (None, 0)]
    if failed:
        print(f"{len(failed)} run(s) failed: {', '.join(failed)}; fix and re-run the same command to resume")
    return 1 if failed else 0


def _print_table(folder: Path, last: int = 10) -> None:
    from td3_rl.cli.results import markdown_table, summarize

    try:
        rows = summarize([folder], key=_sweep_label, last=last)
    except (FileNotFoundError, ValueError):
        return  # nothing evaluated yet
    print(markdown_table(rows, table_columns(last, "sweep")))
