"""``td3-rl sweep``: its options, the scheduler they pick, and the table it prints; also the
table columns and grouping that ``td3-rl table`` and ``td3-rl plot`` use.

Example:
    >>> import argparse
    >>> parser = argparse.ArgumentParser()
    >>> add_sweep_arguments(parser)
    >>> args = parser.parse_args(["--task", "hopper", "--seeds", "0", "1", "--workers", "1"])
    >>> sweep, pool = sweep_and_scheduler(args)
    >>> sweep.sweep_dir.as_posix(), pool.workers
    ('runs/sweeps/hopper', 1)
"""

from __future__ import annotations

import argparse
import difflib
from collections.abc import Callable
from dataclasses import fields
from pathlib import Path
from typing import Any

from td3_rl.cli.options import add_config_arguments, config_from_args, parse_int
from td3_rl.cli.pool import LocalPool
from td3_rl.cli.ray_sweep import RayTune
from td3_rl.cli.results import markdown_table, summarize
from td3_rl.cli.sweep import ABLATIONS, SWEEP_OWNED, Scheduler, Sweep, SweepError, cpu_count, run_sweep
from td3_rl.envs.render import RenderError, check_rendering
from td3_rl.envs.tasks import resolve_env_id
from td3_rl.run_folder.state import SWEEP_FILE
from td3_rl.trainers.config import TD3Config

__all__ = [
    "add_ray_arguments",
    "add_sweep_arguments",
    "group_key",
    "refuse_ray_options",
    "run_sweep_command",
    "sweep_and_scheduler",
    "table_columns",
]

_RAY_OPTIONS = ("address", "cpus_per_run", "gpus_per_run", "max_failures")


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
        >>> group_key("task")
        'task'
        >>> group_key("tsak")
        Traceback (most recent call last):
        ...
        ValueError: cannot group runs by 'tsak': not a config field (did you mean 'task'?); 'sweep' groups by sweep folder
    """
    if name == "sweep":
        return _sweep_label
    known = TD3Config.fill_defaults({})
    if name not in known:
        near = difflib.get_close_matches(name, known, n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else " (e.g. task, seed, lr_critic)"
        raise ValueError(f"cannot group runs by {name!r}: not a config field{hint}; 'sweep' groups by sweep folder")
    return name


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
    """The options of ``td3-rl sweep``: its own, the Ray backend's, then every train option."""
    parser.description = (
        "Run several seeds of one task as parallel processes into one sweep folder; "
        "re-run the same command to resume. Defaults are the task's recipe settings "
        "(init_random_steps 1e4 for halfcheetah, ant, humanoid, 1e3 otherwise)."
    )
    add = parser.add_argument
    add("--seeds", type=parse_int, nargs="+", required=True, metavar="N", help="Seeds to run.")
    add("--workers", type=parse_int, metavar="N", help="Runs at a time (default: min(number of seeds, CPUs)).")
    add(
        "--sweep-dir",
        type=Path,
        metavar="DIR",
        help="Sweep folder (default: runs/sweeps/<task>, or runs/sweeps/<task>-<ablation>).",
    )
    add(
        "--ablation",
        choices=tuple(ABLATIONS),
        default="none",
        help="The paper's ablations: no_cdq (num_critics=1), no_delay (policy_delay=1), "
        "no_smoothing (policy_noise=0), ddpg_style (all three). Default: none.",
    )
    add(
        "--progress-every",
        type=float,
        default=30.0,
        metavar="SECONDS",
        help="Seconds between progress lines (default: 30).",
    )
    add(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="local: a process pool on this machine (the default); ray: one Ray Tune trial per run, "
        "on this machine or a Ray cluster (pip install 'td3_rl[ray]'; docs/ray.md).",
    )
    add_ray_arguments(parser)
    add_config_arguments(parser, TD3Config())
    for action in parser._actions:
        if action.dest in SWEEP_OWNED + ("progress",):  # set by the sweep: hidden, refused
            action.help = argparse.SUPPRESS
        elif action.dest == "task":
            action.required = True
            action.help = action.help.split(" (default:")[0] + " (required)"


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise ValueError(text)
    return value


_positive_float.__name__ = "positive number"  # argparse names the type in its error


def add_ray_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``td3-rl sweep --backend ray`` (all default to ``None``: not given)."""
    add = parser.add_argument_group("Ray backend (--backend ray)").add_argument
    add(
        "--address",
        metavar="ADDRESS",
        help="Ray cluster to run on: auto (the one `ray start` started on this machine), HOST:PORT of its "
        "head node, or ray://HOST:PORT (Ray Client). Default: $RAY_ADDRESS if set, else a local Ray "
        "instance for this sweep.",
    )
    add(
        "--cpus-per-run",
        type=_positive_float,
        metavar="N",
        help="CPUs Ray reserves for each run; also its torch threads (default: 1).",
    )
    add(
        "--gpus-per-run",
        type=float,
        metavar="F",
        help="GPUs Ray reserves for each run, fractions allowed (default: 0); use with --device cuda.",
    )
    add(
        "--max-failures",
        type=parse_int,
        metavar="N",
        help="Retries of a failed run, each from its last checkpoint (default: 3).",
    )


def refuse_ray_options(args: argparse.Namespace) -> None:
    """Raise :class:`SweepError` if a Ray option was given without ``--backend ray``."""
    given = [name for name in _RAY_OPTIONS if getattr(args, name, None) is not None]
    if given:
        flags = ", ".join("--" + name.replace("_", "-") for name in given)
        raise SweepError(f"{flags} {'needs' if len(given) == 1 else 'need'} --backend ray")


def sweep_and_scheduler(args: argparse.Namespace) -> tuple[Sweep, Scheduler]:
    """The sweep and the scheduler that ``td3-rl sweep``'s options ask for (nothing is written);
    :class:`SweepError` for a user mistake."""
    given = config_from_args(args, TD3Config())
    # A config file's seed and run_dir are those of the run that wrote it: the sweep sets its own.
    names = {f.name for f in fields(TD3Config)} - {"task", "progress"}
    from_file = getattr(args, "config_file_fields", frozenset()) & set(SWEEP_OWNED)
    overrides = {k: getattr(given, k) for k in names - from_file if hasattr(args, k)}
    try:
        resolve_env_id(args.task)
    except (ValueError, ImportError) as err:  # unknown, or its package (MuJoCo, pybullet) missing
        raise SweepError(str(err)) from err
    if not 0 < args.progress_every < float("inf"):  # also refuses NaN
        raise SweepError(f"--progress-every must be a positive number of seconds, got {args.progress_every}")
    sweep = Sweep(args.task, list(args.seeds), ablation=args.ablation, overrides=overrides, sweep_dir=args.sweep_dir)
    if getattr(args, "backend", "local") == "ray":
        options = {k: getattr(args, k) for k in _RAY_OPTIONS}
        return sweep, RayTune.for_sweep(sweep, max_concurrent=args.workers, **options)
    refuse_ray_options(args)
    if given.video:  # every run would fail at its start: say so once (Ray's trials may run elsewhere)
        try:
            check_rendering(args.task)
        except (ImportError, RenderError) as err:
            raise SweepError(f"--video, but no video can be recorded here: {err}") from err
    workers = args.workers if args.workers is not None else min(len(sweep.seeds), cpu_count())
    if workers < 1:
        raise SweepError(f"--workers must be >= 1, got {workers}")
    return sweep, LocalPool(workers, max(1, cpu_count() // workers), progress_every=args.progress_every)


def run_sweep_command(args: argparse.Namespace) -> int:
    """Run ``td3-rl sweep`` and print the sweep's table; 0 when every run finished, else 1
    (:class:`SweepError` for a user mistake: nothing was started)."""
    sweep, scheduler = sweep_and_scheduler(args)
    codes = run_sweep(sweep, scheduler)
    try:
        print(markdown_table(summarize([sweep.sweep_dir], key=_sweep_label), table_columns(10, "sweep")))
    except (FileNotFoundError, ValueError):
        pass  # nothing evaluated yet
    failed = [name for name, code in codes.items() if code not in (None, 0)]
    if failed:
        print(f"{len(failed)} run(s) failed: {', '.join(failed)}; fix and re-run the same command to resume")
    return 1 if failed else 0
