"""Seed sweeps: one task, several seeds, each its own ``td3-rl train`` process, resumable.

This is the sweep itself (its config, folder, lock and runs as :class:`Job` s);
:func:`run_sweep` runs the jobs on a :class:`Scheduler`: the local process pool
(:class:`td3_rl.cli.pool.LocalPool`) or Ray Tune (:class:`td3_rl.cli.ray_sweep.RayTune`).
The folder layout and what a re-run does are in docs/ablations.md.

Example:
    >>> sweep = Sweep("hopper", [0, 1], ablation="no_cdq", overrides={"total_steps": 2000})
    >>> sweep.sweep_dir.as_posix(), sweep.run_dir(1).as_posix()
    ('runs/sweeps/hopper-no_cdq', 'runs/sweeps/hopper-no_cdq/seed1')
    >>> cfg = sweep.config(1, threads=1)
    >>> cfg.num_critics, cfg.init_random_steps, cfg.total_steps, cfg.seed
    (1, 1000, 2000, 1)
    >>> config_to_args(cfg)[:4], "--num-critics" in config_to_args(cfg)
    (['--task', 'hopper', '--seed', '1'], True)
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import subprocess
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Protocol

from td3_rl.cli.run_dirs import clear_run_dir, clear_stale_run, is_stale, start_training
from td3_rl.errors import TD3RLError
from td3_rl.run_folder.atomic import write_json_atomic
from td3_rl.run_folder.checkpoint_files import newest_step
from td3_rl.run_folder.lock import RunLock, RunLockedError
from td3_rl.run_folder.state import SWEEP_FILE, folder_state
from td3_rl.trainers.config import TD3Config

__all__ = [
    "ABLATIONS",
    "SWEEP_OWNED",
    "Job",
    "Scheduler",
    "Sweep",
    "SweepError",
    "announce",
    "clear_run_dir",
    "config_to_args",
    "cpu_count",
    "run_sweep",
    "sweep_lock",
    "threads_each",
]

# The paper's ablations (Fujimoto et al., 2018, Table 2) as plain config values.
ABLATIONS: dict[str, dict[str, Any]] = {
    "none": {},
    "no_cdq": {"num_critics": 1},  # one critic: no clipped double-Q
    "no_delay": {"policy_delay": 1},  # actor and targets move every critic step
    "no_smoothing": {"policy_noise": 0.0},  # no target policy smoothing
    "ddpg_style": {"num_critics": 1, "policy_delay": 1, "policy_noise": 0.0},
}
# Fields that do not make runs different experiments: per seed, per machine, or the budget.
NOT_IDENTITY = ("seed", "run_dir", "resume", "progress", "threads", "total_steps")
# Options of `td3-rl train` that a sweep sets itself.
SWEEP_OWNED = ("seed", "run_dir", "resume")


class SweepError(TD3RLError):
    """A user mistake in a sweep (bad options, a sweep folder of another experiment)."""


def config_to_args(config: TD3Config) -> list[str]:
    """``td3-rl train`` options that rebuild ``config``: the task, the seed, then every
    field that differs from :class:`TD3Config`'s defaults.

    Example:
        >>> config_to_args(TD3Config(task="ant", seed=2, hidden_sizes=(64, 64)))
        ['--task', 'ant', '--seed', '2', '--hidden-sizes', '64', '64']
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
        elif isinstance(value, tuple):
            args += [flag, *map(str, value)]
        else:
            args += [flag, repr(value) if isinstance(value, float) else str(value)]
    return args


def cpu_count() -> int:
    """CPUs this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


@contextlib.contextmanager
def sweep_lock(folder: str | Path) -> Iterator[None]:
    """Hold ``<folder>/.lock`` so that two sweeps never run in one folder at once
    (:class:`SweepError` naming the PID of another process that holds it)."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:  # it, or a folder above it, is a file
        raise SweepError(f"cannot create sweep folder {folder}: {err.strerror or err}") from None
    lock = RunLock(folder, what="sweep folder")
    try:
        lock.acquire()
    except RunLockedError as err:
        raise SweepError(f"another sweep is running: {err}") from None
    try:
        yield
    finally:
        lock.release()


# --------------------------------------------------------------------------- jobs
@dataclass
class Job:
    """One run of a sweep: a command writing into a run folder (its output to ``run_dir/stdout.log``)."""

    name: str  # how progress lines name it ("seed 1")
    run_dir: Path
    total_steps: int  # the budget, for progress lines
    argv: list[str] | None  # the command; None when there is nothing to do (finished)
    status: str  # what a scheduler prints first ("starting", "resuming from step 300 of 600")
    finished: Callable[[], bool]  # whether the run is complete, asked when the command exits
    before: Callable[[], None] | None = None  # run just before the command (clear a stale folder)
    env: dict[str, str] = field(default_factory=dict)  # extra environment variables of the command

    def start(self, pass_fds: Sequence[int] = ()) -> subprocess.Popen:
        """Run ``before``, then start the command (see :func:`~td3_rl.cli.run_dirs.start_training`)."""
        if self.before is not None:
            self.before()
        return start_training(self.argv or [], self.run_dir, self.env, pass_fds)

    def failure(self, code: int | None) -> str | None:
        """Why the command that exited with ``code`` failed; ``None`` when the run is finished."""
        if code:
            return f"exit {code}"
        return None if self.finished() else f"exited before step {self.total_steps}"

    def stopped_line(self) -> str:
        """``"<name>: stopped; checkpoint at step <k>"`` (or ``no checkpoint yet``)."""
        step = newest_step(self.run_dir)
        return f"{self.name}: stopped; {'no checkpoint yet' if step is None else f'checkpoint at step {step}'}"


def announce(jobs: Sequence[Job], out: Callable[[str], None]) -> tuple[dict[str, int | None], list[Job]]:
    """Print each job's status; the codes of the finished jobs (``None``) and the jobs to run."""
    for job in jobs:
        out(f"{job.name}: {job.status}")
    return {job.name: None for job in jobs if job.argv is None}, [job for job in jobs if job.argv is not None]


def threads_each(jobs: Sequence[Job], default: int) -> str:
    """The threads the jobs that run will use (``--threads``, a resumed run's own), for the header.

    Example:
        >>> job = lambda n: Job("seed 0", Path("r"), 1, ["train"], "starting", bool, env={"OMP_NUM_THREADS": str(n)})
        >>> threads_each([job(1), job(1)], 2), threads_each([job(1), job(2)], 2), threads_each([], 2)
        ('1', '1-2', '2')
    """
    counts = sorted({int(j.env.get("OMP_NUM_THREADS", default)) for j in jobs if j.argv is not None}) or [default]
    return str(counts[0]) if len(counts) == 1 else f"{counts[0]}-{counts[-1]}"


def _reached(run_dir: Path, total: int) -> bool:
    return (newest_step(run_dir) or 0) >= total


def _saved_threads(run_dir: Path) -> int | None:
    with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
        return int(json.loads((run_dir / "config.json").read_text())["threads"]) or None
    return None


# --------------------------------------------------------------------------- sweeps
@dataclass
class Sweep:
    """The seeds of one task and one setting, each in ``<sweep_dir>/seed<k>``."""

    task: str  # a task name or gymnasium id
    seeds: list[int]
    ablation: str = "none"  # a key of ABLATIONS
    overrides: dict[str, Any] = field(default_factory=dict)  # set on TD3Config.for_task(task), not SWEEP_OWNED
    sweep_dir: Path | None = None  # default runs/sweeps/<task>[-<ablation>]

    def __post_init__(self) -> None:
        if self.ablation not in ABLATIONS:
            raise SweepError(f"unknown ablation {self.ablation!r}: use one of {', '.join(ABLATIONS)}")
        if not self.seeds:
            raise SweepError("give at least one seed")
        if len(set(self.seeds)) != len(self.seeds):
            raise SweepError(f"seeds repeat: {self.seeds}")
        owned = sorted(set(self.overrides) & set(SWEEP_OWNED))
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
        if self.sweep_dir.exists() and not self.sweep_dir.is_dir():
            raise SweepError(f"sweep folder {self.sweep_dir} is a file, not a folder; use another --sweep-dir")
        if folder_state(self.sweep_dir) not in ("absent", "empty"):  # its run would hide the sweep's seeds
            raise SweepError(
                f"sweep folder {self.sweep_dir} holds a run (config.json, checkpoints); use another --sweep-dir"
            )
        try:
            for seed in self.seeds:
                self.template.replace(seed=seed).validate()
        except ValueError as err:
            raise SweepError(str(err)) from err

    @property
    def template(self) -> TD3Config:
        """The config every seed shares (its own seed and run folder aside)."""
        return TD3Config.for_task(self.task).replace(**self.overrides, **ABLATIONS[self.ablation])

    def run_dir(self, seed: int) -> Path:
        return self.sweep_dir / f"seed{seed}"

    def config(self, seed: int, threads: int) -> TD3Config:
        """The config of one seed's fresh run (``threads`` unless the options set it)."""
        cfg = self.template.replace(seed=seed, run_dir=str(self.run_dir(seed)), progress=False)
        return cfg if "threads" in self.overrides else cfg.replace(threads=threads)

    def identity(self) -> dict[str, Any]:
        """The shared config without the fields that may change between invocations."""
        return {k: v for k, v in self.template.to_dict().items() if k not in NOT_IDENTITY}

    def _differences(self, saved: dict[str, Any]) -> list[str]:
        given = {"task": self.task, "ablation": self.ablation}
        diffs = [f"{k}: saved {saved[k]!r}, given {v!r}" for k, v in given.items() if saved[k] != v]
        mine = self.identity()
        # A field added to TD3Config after the sweep was written holds its default there.
        theirs = {
            k: v for k, v in TD3Config.fill_defaults(saved["config"]).items() if k in mine or k in saved["config"]
        }
        keys = sorted(set(mine) | set(theirs))
        return diffs + [
            f"{k}: saved {theirs.get(k)!r}, given {mine.get(k)!r}" for k in keys if theirs.get(k) != mine.get(k)
        ]

    def record(self) -> None:
        """Check ``sweep.json`` against this sweep, then write it (seeds joined);
        :class:`SweepError` when the folder holds a sweep of another task, ablation or config."""
        path = self.sweep_dir / SWEEP_FILE
        seeds = list(self.seeds)
        if path.is_file():
            try:
                saved = json.loads(path.read_text())
                diffs = self._differences(saved)
            except (ValueError, KeyError, TypeError) as err:
                raise SweepError(
                    f"{path} is not a sweep file ({err}); move it away or use another --sweep-dir"
                ) from err
            if diffs:
                raise SweepError(
                    f"sweep folder {self.sweep_dir} holds another experiment ({'; '.join(diffs)}); "
                    "use the same options or another --sweep-dir"
                )
            seeds = list(saved.get("seeds", [])) + [s for s in seeds if s not in saved.get("seeds", [])]
        self.sweep_dir.mkdir(parents=True, exist_ok=True)
        overrides = {k: list(v) if isinstance(v, tuple) else v for k, v in self.overrides.items()}
        record = {"task": self.task, "ablation": self.ablation, "seeds": seeds, "overrides": overrides}
        write_json_atomic(path, {**record, "total_steps": self.template.total_steps, "config": self.identity()})

    def job(self, seed: int, threads: int) -> Job:
        """The :class:`Job` of one seed from the state of its run folder: skip a finished run,
        resume one with a checkpoint, start one without (clearing what a dead run left)."""
        total, run_dir = self.template.total_steps, self.run_dir(seed)
        step = newest_step(run_dir)
        train = [sys.executable, "-m", "td3_rl.cli", "train"]
        argv, before = None, None
        if step is not None and step >= total:
            status = f"finished ({step}/{total} steps), skipped"
        elif step is not None:
            argv = train + ["--run-dir", str(run_dir), "--resume", "--total-steps", str(total), "--no-progress"]
            status = f"resuming from step {step} of {total}"
            threads = _saved_threads(run_dir) or threads  # a resumed run keeps its config
        else:
            cfg = self.config(seed, threads)
            argv, threads = train + config_to_args(cfg), cfg.threads or threads
            stale = is_stale(run_dir)
            status = "restarting (it stopped before its first checkpoint)" if stale else "starting"
            before = functools.partial(clear_stale_run, run_dir) if stale else None
        env = {"OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
        return Job(
            f"seed {seed}", run_dir, total, argv, status, functools.partial(_reached, run_dir, total), before, env
        )

    def jobs(self, threads: int) -> list[Job]:
        """:meth:`job` of every seed."""
        return [self.job(seed, threads) for seed in self.seeds]


# --------------------------------------------------------------------------- schedulers
class Scheduler(Protocol):
    """What runs a sweep's jobs: the local process pool or Ray Tune.

    A scheduler starts each job (:meth:`Job.start`), reports progress and stops every
    command with SIGINT (a checkpoint) on Ctrl-C or SIGTERM, raising ``KeyboardInterrupt``
    once they have stopped.
    """

    threads: int  # torch threads of a run whose options do not set them

    def session(self) -> AbstractContextManager[None]:
        """Hold what the jobs run on (a Ray connection) while the sweep runs; refuse early."""

    def describe(self, jobs: Sequence[Job]) -> str:
        """Where and how the jobs run, for the sweep's header line."""

    def run(self, sweep: Sweep, jobs: Sequence[Job]) -> dict[str, int | None]:
        """Run the jobs; job name -> ``None`` (finished before), ``0`` (finished now) or a failure code."""


def run_sweep(sweep: Sweep, scheduler: Scheduler, out: Callable[[str], None] = print) -> dict[str, int | None]:
    """Lock and record the sweep folder, work out the jobs, print the header line and run them
    (:class:`SweepError`: another sweep holds the folder, or it holds another experiment)."""
    with scheduler.session(), sweep_lock(sweep.sweep_dir):
        sweep.record()
        jobs = sweep.jobs(scheduler.threads)
        header = f"{sweep.task}, ablation {sweep.ablation}, seeds {sweep.seeds}, {scheduler.describe(jobs)}"
        out(f"sweep {sweep.sweep_dir}: {header}")
        return scheduler.run(sweep, jobs)
