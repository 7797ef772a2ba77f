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
seeds join the sweep. A run folder that a live process holds (a training started
by hand into it) is never cleared: that run is refused with one line naming the
process.

This module is the sweep itself: its config, folder and lock, and its runs as
:class:`Job` s. Two :class:`Scheduler` s run the jobs, the same commands into the
same folders: the local process pool (:class:`td3_rl.cli.pool.LocalPool`) and Ray
Tune, on this machine or a cluster (:class:`td3_rl.cli.ray_sweep.RayTune`);
:func:`run_sweep` drives either. The command line is :mod:`td3_rl.cli.sweep_command`.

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

import contextlib
import functools
import json
import os
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Protocol

from td3_rl.cli.run_dirs import LOG_FILE, TRIAL_LOCK_FILE, checkpoint_step, clear_run_dir, clear_stale_run
from td3_rl.errors import TD3RLError
from td3_rl.run_folder.atomic import write_json_atomic
from td3_rl.run_folder.lock import LOCK_FILE, RunLock, RunLockedError
from td3_rl.trainers.config import TD3Config

__all__ = [
    "ABLATIONS",
    "SWEEP_OWNED",
    "Job",
    "Scheduler",
    "Sweep",
    "SweepError",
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
SWEEP_FILE = "sweep.json"
# Fields that do not make runs different experiments: per seed, per machine, or the budget.
NOT_IDENTITY = ("seed", "run_dir", "resume", "progress", "threads", "total_steps")
# What a run folder holds besides the run's outputs: the child's output and the locks.
_NOT_OUTPUTS = (LOG_FILE, LOCK_FILE, TRIAL_LOCK_FILE)
# Options of `td3-rl train` that a sweep sets itself.
SWEEP_OWNED = ("seed", "run_dir", "resume")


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


# --------------------------------------------------------------------------- the folder
@contextlib.contextmanager
def sweep_lock(folder: str | Path) -> Iterator[None]:
    """Hold ``<folder>/.lock`` so that two sweeps never run in one folder at once
    (a :class:`~td3_rl.run_folder.lock.RunLock`; each run folder has its own).

    Raises:
        SweepError: another process holds the lock (the message names its PID).
    """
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
    """One run of a sweep: a command writing into a run folder.

    Attributes:
        name: how progress lines name it (``"seed 1"``).
        run_dir: its run folder; the command's output goes to ``run_dir/stdout.log``.
        total_steps: the budget, for progress lines.
        argv: the command; ``None`` when there is nothing to do (finished).
        status: what a scheduler prints when it starts (``"starting"``, ``"resuming from step 300"``).
        finished: whether the run is complete (checked after the command exits).
        before: run just before the command starts (clear a stale folder, write settings);
            a :class:`~td3_rl.run_folder.lock.RunLockedError` from it refuses the run.
        env: extra environment variables of the command.
    """

    name: str
    run_dir: Path
    total_steps: int
    argv: list[str] | None
    status: str
    finished: Callable[[], bool]
    before: Callable[[], None] | None = None
    env: dict[str, str] = field(default_factory=dict)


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
                stale = run_dir.is_dir() and any(p.name not in _NOT_OUTPUTS for p in run_dir.iterdir())
                status = "restarting (it stopped before its first checkpoint)" if stale else "starting"
                before = functools.partial(clear_stale_run, run_dir) if stale else None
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


def threads_each(jobs: list[Job], default: int) -> str:
    """The threads the jobs that run will use (``--threads``, a resumed run's own), for the header.

    Example:
        >>> job = lambda n: Job("seed 0", Path("r"), 1, ["train"], "starting", bool, env={"OMP_NUM_THREADS": str(n)})
        >>> threads_each([job(1), job(1)], 2), threads_each([job(1), job(2)], 2), threads_each([], 2)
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


# --------------------------------------------------------------------------- schedulers
class Scheduler(Protocol):
    """What runs a sweep's jobs: the local process pool or Ray Tune.

    A scheduler starts each job's command (after its ``before``), reports progress
    and stops every command with SIGINT (a checkpoint) on Ctrl-C or SIGTERM,
    raising ``KeyboardInterrupt`` once they have stopped.
    """

    threads: int  # torch threads of a run whose options do not set them

    def session(self) -> AbstractContextManager[None]:
        """Hold what the jobs run on (a Ray connection) while the sweep runs; refuse early."""
        ...

    def describe(self, jobs: Sequence[Job]) -> str:
        """Where and how the jobs run, for the sweep's header line."""
        ...

    def run(self, sweep: Sweep, jobs: Sequence[Job]) -> dict[str, int | None]:
        """Run the jobs; job name -> ``None`` (finished before), ``0`` (finished now) or a failure code."""
        ...


def run_sweep(sweep: Sweep, scheduler: Scheduler, out: Callable[[str], None] = print) -> dict[str, int | None]:
    """Run ``sweep`` on ``scheduler``: lock and record the sweep folder, work out the jobs
    from the run folders, print the header line and run them.

    Raises:
        SweepError: another sweep holds the folder, or it holds another experiment.
    """
    with scheduler.session(), sweep_lock(sweep.sweep_dir):
        sweep.record()
        jobs = sweep.jobs(scheduler.threads)
        out(
            f"sweep {sweep.sweep_dir}: {sweep.task}, ablation {sweep.ablation}, seeds {sweep.seeds}, "
            f"{scheduler.describe(jobs)}"
        )
        return scheduler.run(sweep, jobs)
