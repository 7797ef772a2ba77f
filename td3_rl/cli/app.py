"""The ``td3-rl`` command and the command line of the recipes.

Subcommands (one configure function and one run function each, registered in
:data:`SUBCOMMANDS`; add one with :func:`register_subcommand`):

* ``td3-rl train [--task hopper --seed 3 ...]`` - every :class:`~td3_rl.trainers.config.TD3Config`
  field is an option, generated from the dataclass (help text, default, choices);
  ``td3-rl train --run-dir RUN --resume --total-steps 2e6`` continues a run with its
  saved settings;
* ``td3-rl eval RUN_DIR [--episodes 10] [--video out.mp4] [--seed S]``;
* ``td3-rl plot RUN_DIR [RUN_DIR ...] -o curves.png``.

User mistakes (unknown task, bad value, missing run folder or checkpoint) end in
one line on stderr and exit code 2, without a traceback.

"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from td3_rl.cli import sweep
from td3_rl.cli.options import (
    CommandError,
    add_config_arguments,
    check_config,
    parse_int,
    resolve_config,
    user_errors,
)
from td3_rl.trainers.config import TD3Config

__all__ = [
    "Subcommand",
    "SUBCOMMANDS",
    "register_subcommand",
    "run_recipe",
    "build_parser",
    "main",
]


def _train_and_report(config: TD3Config) -> dict[str, Any]:
    """Run :func:`td3_rl.train.train` and print where the results went."""
    from td3_rl.trainers import training

    # Raised before any work: an occupied run folder, --resume without a run or with
    # another config (ConfigMismatchError, a ValueError subclass).
    mismatch = training.ConfigMismatchError
    from td3_rl.trainers.checkpoint import CheckpointError
    from td3_rl.trainers.hook import NonFiniteLossError

    # NaN losses and damaged checkpoints keep what was saved; a missing logger
    # package (tensorboard, wandb) fails before any work.
    with user_errors(FileNotFoundError, FileExistsError, mismatch, NonFiniteLossError, CheckpointError, ImportError):
        summary = training.train(config)
    final = summary.get("final_eval_mean")
    print(
        f"{config.task}: final evaluation return {final if final is None else f'{final:.1f}'}; "
        f"run folder {summary.get('run_dir', config.resolved_run_dir)}"
    )
    return summary


def run_recipe(
    config: TD3Config, argv: Sequence[str] | None = None, *, description: str | None = None
) -> dict[str, Any]:
    """Parse command-line overrides of a recipe's config, validate, and train.

    Args:
        config: the recipe's settings (also the defaults ``--help`` shows).
        argv: arguments (default: ``sys.argv[1:]``).
        description: text shown by ``--help`` (a recipe passes its ``__doc__``).

    Returns:
        The summary dict of :func:`td3_rl.train.train`.
    """
    parser = argparse.ArgumentParser(
        description=description or f"Train TD3 on {config.task}.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_config_arguments(parser, config)
    try:
        cfg = resolve_config(parser.parse_args(argv), config)
        check_config(cfg)
        return _train_and_report(cfg)
    except CommandError as err:
        parser.exit(2, f"{parser.prog}: error: {err}\n")
    except KeyboardInterrupt as err:  # td3_rl.trainers.training.TrainingInterrupted says where it saved
        parser.exit(130, f"{parser.prog}: {err or 'interrupted'}\n")


# --------------------------------------------------------------------------
# Subcommands
# --------------------------------------------------------------------------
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


def _configure_train(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config",
        type=Path,
        metavar="CONFIG_JSON",
        help="Start from this saved config.json (e.g. of an earlier run); options override it.",
    )
    add_config_arguments(p, TD3Config())


def _run_train(args: argparse.Namespace) -> int:
    with user_errors(FileNotFoundError, ValueError):
        if args.config:
            base = TD3Config.load(args.config)
        else:  # the task's recipe settings, as the recipes and `td3-rl sweep` use
            base = TD3Config.for_task(getattr(args, "task", TD3Config().task))
    config = resolve_config(args, base)
    check_config(config)
    _train_and_report(config)
    return 0


def _configure_eval(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="Run folder with checkpoints/.")
    p.add_argument("--episodes", type=parse_int, default=10, help="Deterministic episodes (default: 10).")
    p.add_argument("--video", type=Path, metavar="OUT_MP4", help="Write the first episode as an MP4 here.")
    p.add_argument(
        "--seed", type=parse_int, help="Seed of the evaluation env (default: the run's seed + 10000, as in training)."
    )
    p.add_argument("--device", default="cpu", help="Device of the policy (default: cpu).")


def _run_eval(args: argparse.Namespace) -> int:
    from td3_rl.envs.tasks import make_env
    from td3_rl.trainers import checkpoint
    from td3_rl.trainers.evaluate import evaluate_policy

    damaged = checkpoint.CheckpointError  # a damaged or foreign checkpoint
    with user_errors(FileNotFoundError, ValueError, damaged):
        if args.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
        policy, config = checkpoint.load_policy(args.run_dir, device=args.device)
        env = make_env(config.task, device=args.device, render=args.video is not None)
    seed = config.seed + 10_000 if args.seed is None else args.seed
    try:
        result = evaluate_policy(policy, env, args.episodes, video_path=args.video, seed=seed)
    finally:
        env.close()
    print(f"{config.task}: {result['mean']:.1f} ± {result['std']:.1f} over {args.episodes} episodes (seed {seed})")
    if args.video is not None:
        print(f"video: {args.video}")
    return 0


def _configure_plot(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "run_dirs",
        nargs="+",
        type=Path,
        metavar="RUN_DIR",
        help="Run folders, or folders holding runs (e.g. runs/hopper).",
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

    with user_errors(FileNotFoundError, ValueError):
        key = sweep.group_key(args.by)
        out = plot_runs(args.run_dirs, args.output, key=key, title=args.title)
    print(f"wrote {out}")
    return 0


register_subcommand(
    "train",
    "Train TD3 (every config field is an option). Defaults are the task's recipe settings "
    "(init_random_steps 1e4 for halfcheetah, ant, humanoid, 1e3 otherwise).",
    _configure_train,
    _run_train,
)
register_subcommand(
    "eval", "Evaluate a run's latest checkpoint; optionally record a video.", _configure_eval, _run_eval
)
register_subcommand("plot", "Plot evaluation curves, mean ± std across runs of each task.", _configure_plot, _run_plot)


# --------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    """The ``td3-rl`` parser with every registered subcommand."""
    parser = argparse.ArgumentParser(prog="td3-rl", description="TD3 on PyBullet tasks with TorchRL.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for cmd in SUBCOMMANDS.values():
        p = sub.add_parser(cmd.name, help=cmd.help, description=cmd.help)
        cmd.configure(p)
        p.set_defaults(_run=cmd.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``td3-rl``; returns the exit code.

    Example:
        >>> main(["plot", "/no/such/run"])  # prints "td3-rl plot: error: ..." to stderr
        2
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except CommandError as err:
        print(f"{parser.prog} {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as err:  # training saved a checkpoint first (TrainingInterrupted)
        print(f"{parser.prog} {args.command}: {err or 'interrupted'}", file=sys.stderr)
        return 130


# --------------------------------------------------------------------------
# Sweeps and tables (td3_rl.cli.sweep)
# --------------------------------------------------------------------------
def _configure_sweep(p: argparse.ArgumentParser) -> None:
    sweep.add_sweep_arguments(p)


def _run_sweep(args: argparse.Namespace) -> int:
    with user_errors(sweep.SweepError):
        return sweep.run_sweep_command(args)


def _configure_table(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "paths",
        nargs="+",
        type=Path,
        metavar="SWEEP_OR_RUN_DIR",
        help="Sweep folders, run folders, or folders holding them.",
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


def _run_table(args: argparse.Namespace) -> int:
    from td3_rl.cli.results import markdown_table, summarize

    with user_errors(FileNotFoundError, ValueError):
        if args.last < 1:
            raise ValueError(f"--last must be >= 1, got {args.last}")
        rows = summarize(args.paths, key=sweep.group_key(args.group_by), last=args.last)
    print(markdown_table(rows, sweep.table_columns(args.last, args.group_by), digits=args.digits))
    return 0


register_subcommand(
    "sweep",
    "Run seeds of one task in parallel processes into a sweep folder (resumable).",
    _configure_sweep,
    _run_sweep,
)
register_subcommand(
    "table",
    "Markdown table of sweeps or runs: the paper's max average return and last-10 return.",
    _configure_table,
    _run_table,
)


if __name__ == "__main__":
    sys.exit(main())
