"""The ``td3-rl`` command (``train``, ``eval``, ``export``, ``plot``, ``sweep``, ``table``;
add one with :func:`register_subcommand`) and the command line of the recipes.

Every :class:`~td3_rl.trainers.config.TD3Config` field is an option of ``train``;
``td3-rl train --run-dir RUN --resume --total-steps 2e6`` continues a run with its
saved settings. User mistakes end in one line on stderr and exit code 2, before any
work starts; SIGINT/SIGTERM stop training with a checkpoint (exit 130/143;
docs/reliability.md).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import os
import sys
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from td3_rl._fast import mkl_kernels
from td3_rl.cli import policy_commands, sweep_command
from td3_rl.cli.options import (
    CommandError,
    add_config_arguments,
    check_config,
    check_output_file,
    config_from_args,
    parse_int,
    parse_override,
    resolve_config,
    user_errors,
)
from td3_rl.errors import TD3RLError
from td3_rl.trainers.config import MAX_COUNT, TD3Config

__all__ = [
    "Subcommand",
    "SUBCOMMANDS",
    "register_subcommand",
    "run_recipe",
    "build_parser",
    "main",
]


def _check_and_train(config: TD3Config, options: dict[str, Any]) -> dict[str, Any]:
    """Check the config, run :func:`td3_rl.trainers.training.train` and print where the results went."""
    from td3_rl.trainers import training
    from td3_rl.trainers.resume import check_total_steps

    check_total_steps(config, options.get("checkpoint"))  # before check_config: its total_steps checks mislead
    check_config(config)

    # td3_rl's own errors (TD3RLError) reach main() as they are. Of the builtin ones:
    # FileNotFoundError (--resume without a run, --from an unknown checkpoint), FileExistsError
    # (a fresh run into a saved one, without --overwrite), ImportError (the logger's package),
    # and, during training, OSError (a full disk) and MemoryError; what was saved is kept.
    with user_errors(OSError, ImportError, MemoryError):
        summary = training.train(config, **options)
    final = summary.get("final_eval_mean")
    print(
        f"{config.task}: final evaluation return {final if final is None else f'{final:.1f}'}; "
        f"run folder {summary.get('run_dir', config.resolved_run_dir)}"
    )
    return summary


def run_recipe(
    config: TD3Config, argv: Sequence[str] | None = None, *, description: str | None = None
) -> dict[str, Any]:
    """Train on a recipe's ``config`` (the defaults ``--help`` shows) changed by the options in
    ``argv`` (default: ``sys.argv[1:]``); returns :func:`td3_rl.train`'s summary."""
    parser = _Parser(
        description=description or f"Train TD3 on {config.task}.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _add_run_options(parser)  # the same run options as `td3-rl train`
    add_config_arguments(parser, config)
    from td3_rl.run_folder.signals import restore_default_sigint

    restore_default_sigint()
    _quiet_torchrl()
    try:
        with _one_line_warnings(parser.prog):
            args = parser.parse_args(argv)
            _refuse_bad_environment()
            return _check_and_train(*_train_options(args, resolve_config(args, config)))
    except TD3RLError as err:  # a CommandError or any other error td3_rl reports on purpose
        parser.exit(2, f"{parser.prog}: error: {err}\n")
    except KeyboardInterrupt as err:  # td3_rl.trainers.training.TrainingInterrupted says where it saved
        parser.exit(getattr(err, "exit_code", 130), f"{parser.prog}: {_interrupted(err, 'train')}\n")


@dataclass(frozen=True)
class Subcommand:
    """One ``td3-rl`` subcommand: ``configure`` adds its arguments, ``run`` does the work."""

    name: str
    help: str
    configure: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int | None]


SUBCOMMANDS: dict[str, Subcommand] = {}


def register_subcommand(
    name: str,
    help: str,
    configure: Callable[[argparse.ArgumentParser], None],
    run: Callable[[argparse.Namespace], int | None],
) -> None:
    """Add (or replace) a subcommand of ``td3-rl``."""
    SUBCOMMANDS[name] = Subcommand(name, help, configure, run)


def _add_run_options(p: argparse.ArgumentParser) -> None:
    """The options of a training that are not config fields: ``--overwrite``, ``--from``, ``--override``."""
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="Start afresh in a run folder that holds a saved run, deleting that run's outputs "
        "(config.json, evaluations.csv, logs/, checkpoints/, replay/, final.mp4). A folder whose run "
        "never wrote a checkpoint starts afresh without it.",
    )
    p.add_argument(
        "--from",
        dest="from_checkpoint",
        metavar="CHECKPOINT",
        help="With --resume: continue from this checkpoint of the run (step_N, interrupt_step_N, N or its path) "
        "instead of the newest good one; newer checkpoints, and best.pt if newer, move to checkpoints/abandoned/.",
    )
    p.add_argument(
        "--override",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="With --resume: change an algorithm setting from the checkpoint's (e.g. lr_critic=3e-4; "
        "repeatable). Resume refuses other changes of the algorithm; runtime settings (threads, device, "
        "eval and checkpoint intervals, total_steps, logger, progress) change freely.",
    )


def _configure_train(p: argparse.ArgumentParser) -> None:
    _add_run_options(p)
    add_config_arguments(p, TD3Config())


def _train_options(args: argparse.Namespace, config: TD3Config) -> tuple[TD3Config, dict[str, Any]]:
    """The config with ``--override`` applied and ``train``'s keyword arguments; clashes refused."""
    from td3_rl.trainers.resume import check_allow_changes

    if args.overwrite and config.resume:
        raise CommandError("--overwrite and --resume clash: --overwrite starts the run afresh, --resume continues it")
    if args.from_checkpoint is not None and not config.resume:
        raise CommandError("--from names the checkpoint to resume from: it needs --resume")
    if args.override and not config.resume:
        raise CommandError("--override changes a setting on --resume; a new run takes the option itself")
    if args.config is not None and config.resume:
        raise CommandError("--config and --resume clash: a resumed run starts from its own config.json")
    with user_errors(ValueError):
        overrides = dict(parse_override(text) for text in args.override)
    check_allow_changes(overrides)
    changes = {name: value for name, value in overrides.items() if value is not ...}
    for name, value in changes.items():
        if hasattr(args, name) and getattr(config, name) != value:
            raise CommandError(
                f"{name} is given twice, by --{name.replace('_', '-')} and by --override, with two values"
            )
    options = {"overwrite": args.overwrite, "checkpoint": args.from_checkpoint, "allow_changes": tuple(overrides)}
    return config.replace(**changes), options


def _run_train(args: argparse.Namespace) -> int:
    task = config_from_args(args, TD3Config()).task  # the option's, or --config's
    # the task's recipe settings, as the recipes and `td3-rl sweep` use, under the options given
    config, options = _train_options(args, resolve_config(args, TD3Config.for_task(task)))
    _check_and_train(config, options)
    return 0


def _configure_plot(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "run_dirs",
        nargs="+",
        type=Path,
        metavar="RUN_DIR",
        help="Run folders, folders holding runs (e.g. runs/hopper), or folders of seed*.csv curves "
        "(e.g. docs/results/hopper500k).",
    )
    p.add_argument("-o", "--output", type=Path, default=Path("curves.png"), help="PNG to write (default: curves.png).")
    p.add_argument(
        "--by",
        default="task",
        help="Config field to group runs by, one panel each (default: task), or 'sweep': one panel per "
        "sweep folder (e.g. the ablations of a task), as td3-rl table --group-by sweep.",
    )
    p.add_argument("--title", help="Figure title.")


def _run_plot(args: argparse.Namespace) -> int:
    from td3_rl.cli.results import plot_runs

    check_output_file(args.output, "--output")
    with user_errors(FileNotFoundError, ValueError):
        key = sweep_command.group_key(args.by)
        out = plot_runs(args.run_dirs, args.output, key=key, title=args.title)
    print(f"wrote {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The ``td3-rl`` parser with every registered subcommand."""
    parser = _Parser(prog="td3-rl", description="TD3 on PyBullet tasks with TorchRL.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for cmd in SUBCOMMANDS.values():
        p = sub.add_parser(cmd.name, help=cmd.help, description=cmd.help)
        cmd.configure(p)
        p.set_defaults(_run=cmd.run)
        parser.commands[cmd.name] = p
    return parser


class _Parser(argparse.ArgumentParser):
    """argparse's errors as one line (``td3-rl train: error: ...``), without the usage block."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.commands: dict[str, argparse.ArgumentParser] = {}  # the subcommands' parsers, by name

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


@contextlib.contextmanager
def _one_line_warnings(prefix: str) -> Iterator[None]:
    """Warnings (a damaged checkpoint skipped, a folder started afresh) as one stderr line each."""

    def show(message, category, filename, lineno, file=None, line=None):
        print(f"{prefix}: warning: {message}", file=sys.stderr if file is None else file)

    with warnings.catch_warnings():  # restores showwarning on the way out
        warnings.showwarning = show
        yield


def _quiet_torchrl() -> None:
    """Drop TorchRL's INFO lines (storage sizes, ANSI-coloured even in a log file) from the command
    line's output, sweep children included; an ``RL_LOGGING_LEVEL`` the user set decides instead."""
    if "RL_LOGGING_LEVEL" not in os.environ:
        os.environ["RL_LOGGING_LEVEL"] = "WARNING"  # read by torchrl when it is first imported
        logging.getLogger("torchrl").setLevel(logging.WARNING)  # in case it already was


def _refuse_bad_environment() -> None:
    """Refuse a misspelt kernel setting, which would otherwise leave MKL's own kernels in place unsaid."""
    problem = mkl_kernels.setting_problem()
    if problem:
        raise CommandError(problem)


def _interrupted(err: KeyboardInterrupt, command: str) -> str:
    """What an interrupt stopped: training says so itself; a bare Ctrl-C came before it began."""
    if str(err):
        return str(err)
    return "interrupted before training started; nothing was written" if command == "train" else "interrupted"


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``td3-rl``; returns the exit code.

    Example:
        >>> main(["plot", "/no/such/run"])  # prints "td3-rl plot: error: ..." to stderr
        2
    """
    from td3_rl.run_folder.signals import restore_default_sigint

    restore_default_sigint()  # started with SIGINT ignored (`cmd &` in a script): Ctrl-C works all the same
    _quiet_torchrl()
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    if unknown:  # argparse would blame `td3-rl`, not the subcommand whose --help lists the options
        parser.commands[args.command].error(f"unrecognized arguments: {' '.join(unknown)}")
    prog = f"{parser.prog} {args.command}"
    try:
        with _one_line_warnings(prog):
            _refuse_bad_environment()
            return int(args._run(args) or 0)
    except TD3RLError as err:  # a CommandError or any other error td3_rl reports on purpose
        print(f"{prog}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as err:  # training saved a checkpoint first (TrainingInterrupted)
        print(f"{prog}: {_interrupted(err, args.command)}", file=sys.stderr)
        return getattr(err, "exit_code", 130)


def _configure_table(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "paths",
        nargs="+",
        type=Path,
        metavar="SWEEP_OR_RUN_DIR",
        help="Sweep folders, run folders, folders holding them, or folders of seed*.csv curves.",
    )
    p.add_argument(
        "--last",
        type=parse_int,
        default=10,
        metavar="N",
        help="Evaluations per seed averaged for the last-N column (default: 10, the paper's Table 2).",
    )
    p.add_argument(
        "--group-by",
        default="sweep",
        metavar="FIELD",
        help="One row per sweep folder ('sweep', the default; runs outside a sweep by task) "
        "or per value of a config field (e.g. task, which pools ablations of a task).",
    )
    p.add_argument("--digits", type=parse_int, default=1, metavar="N", help="Decimals (default: 1).")
    p.add_argument(
        "--per-seed",
        action="store_true",
        help="One row per run instead of per group: its best evaluation and the step of it, "
        "its last-N average and its final evaluation.",
    )
    p.add_argument(
        "--reach",
        type=float,
        metavar="RETURN",
        help="With --per-seed: add the first step whose evaluation reaches RETURN "
        "(e.g. a published figure), or 'never'.",
    )


def _run_table(args: argparse.Namespace) -> int:
    from td3_rl.cli.results import markdown_table, per_seed_columns, per_seed_rows, summarize

    with user_errors(FileNotFoundError, ValueError):
        if not 1 <= args.last <= MAX_COUNT:
            raise ValueError(f"--last must lie in [1, {MAX_COUNT:.0e}], got {args.last}")
        if not 0 <= args.digits <= 12:
            raise ValueError(f"--digits must lie in [0, 12], got {args.digits}")
        if args.reach is not None and not (args.per_seed and math.isfinite(args.reach)):
            raise ValueError("--reach needs --per-seed and a finite return")
        if args.per_seed:
            rows = per_seed_rows(args.paths, last=args.last, reach=args.reach)
            repeated = len({(r["task"], r["seed"]) for r in rows}) < len(rows)  # say which run is which
            columns = per_seed_columns(args.last, args.reach, runs=repeated)
        else:
            rows = summarize(args.paths, key=sweep_command.group_key(args.group_by), last=args.last)
            columns = sweep_command.table_columns(args.last, args.group_by)
    print(markdown_table(rows, columns, digits=args.digits))
    return 0


# the subcommands, in --help's order
for _command in [
    (
        "train",
        "Train TD3 (every config field is an option). Defaults are the task's recipe settings "
        "(init_random_steps 1e4 for halfcheetah, ant, humanoid, 1e3 otherwise).",
        _configure_train,
        _run_train,
    ),
    (
        "eval",
        "Evaluate a run's checkpoint (latest, best or a chosen one); optionally record a video.",
        policy_commands.configure_eval,
        policy_commands.run_eval,
    ),
    (
        "export",
        "Export a run's actor (torch.export or TorchScript) for use without td3_rl.",
        policy_commands.configure_export,
        policy_commands.run_export,
    ),
    ("plot", "Plot evaluation curves, mean ± std across runs of each task.", _configure_plot, _run_plot),
    (
        "sweep",
        "Run seeds of one task in parallel processes into a sweep folder (resumable).",
        sweep_command.add_sweep_arguments,
        sweep_command.run_sweep_command,
    ),
    (
        "table",
        "Markdown table of sweeps or runs: the paper's max average return and last-10 return.",
        _configure_table,
        _run_table,
    ),
]:
    register_subcommand(*_command)


if __name__ == "__main__":
    sys.exit(main())
