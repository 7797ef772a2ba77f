"""``td3-rl eval`` and ``td3-rl export``: a run's saved policy, evaluated (with a video) or exported.

Each checks its arguments before a checkpoint is read or an env built; a mistake is a
:class:`~td3_rl.cli.options.CommandError`, one line and exit code 2 from ``td3-rl``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from td3_rl.cli.options import CommandError, check_output_file, parse_int, user_errors
from td3_rl.trainers.config import MAX_COUNT, MAX_SEED

__all__ = ["configure_eval", "run_eval", "configure_export", "run_export"]


def configure_eval(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="Run folder with checkpoints/.")
    p.add_argument("--episodes", type=parse_int, default=10, help="Deterministic episodes (default: 10).")
    p.add_argument("--video", type=Path, metavar="OUT_MP4", help="Write the first episode as an MP4 here.")
    p.add_argument(
        "--seed", type=parse_int, help="Seed of the evaluation env (default: the run's seed + 10000, as in training)."
    )
    p.add_argument("--device", default="cpu", help="Device of the policy (default: cpu).")
    _add_checkpoint_argument(p)


def _add_checkpoint_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--checkpoint",
        default="latest",
        metavar="WHICH",
        help="Which checkpoint: latest (default), best (the best evaluation so far), a step (300000) "
        "or a checkpoint file.",
    )


def _check_eval_args(args: argparse.Namespace) -> None:
    """Every ``td3-rl eval`` argument checked before a checkpoint is read or an env built."""
    from td3_rl.trainers.config import device_problem

    if not 1 <= args.episodes <= MAX_COUNT:
        raise CommandError(f"--episodes must lie in [1, {MAX_COUNT:.0e}], got {args.episodes}")
    if args.seed is not None and not 0 <= args.seed <= MAX_SEED:
        raise CommandError(f"--seed must lie in [0, 2**32 - 1], got {args.seed}")
    problem = device_problem(args.device)
    if problem:
        raise CommandError(problem.replace("device", "--device", 1))
    if args.run_dir.exists() and not args.run_dir.is_dir():
        raise CommandError(f"run folder {args.run_dir} is a file, not a folder")
    if args.video is not None:
        if args.video.suffix.lower() != ".mp4":
            raise CommandError(f"--video must name an .mp4 file, got {args.video}")
        check_output_file(args.video, "--video")


def run_eval(args: argparse.Namespace) -> int:
    from td3_rl.envs.render import check_rendering
    from td3_rl.envs.tasks import make_env
    from td3_rl.run_folder.lock import RunLock
    from td3_rl.trainers import checkpoint
    from td3_rl.trainers import policy as policies
    from td3_rl.trainers.evaluate import evaluate_policy

    _check_eval_args(args)
    # A video written into the run folder is a write: one writer at a time.
    video_in_run = args.video is not None and args.video.absolute().is_relative_to(args.run_dir.absolute())
    lock = RunLock(args.run_dir) if video_in_run and args.run_dir.is_dir() else None
    if lock is not None:
        lock.acquire()  # a RunLockedError reaches main() as a one-line error
    try:
        with user_errors(FileNotFoundError, ValueError):  # a damaged checkpoint is a TD3RLError
            policy = policies.load_policy(args.run_dir, args.checkpoint, device=args.device)
            config = policy.config
        if policy.env_builder != checkpoint.DEFAULT_ENV_BUILDER:
            raise CommandError(
                f"{args.run_dir} was trained on the env of create_env_fn={policy.env_builder}, which td3-rl eval "
                "cannot rebuild: evaluate it in Python, td3_rl.evaluate_policy(td3_rl.load_policy(run).module, "
                "env, 10) with env from that function"
            )
        with user_errors(ValueError, ImportError):  # a task that needs a package not installed (MuJoCo)
            if args.video is not None:
                check_rendering(config.task)  # a renderer that fails says so before any episode
            env = make_env(config.task, device=args.device, render=args.video is not None)
        seed = config.seed + 10_000 if args.seed is None else args.seed
        try:
            with user_errors(ImportError):  # a renderer's package (pygame) is missing: found on the first frame
                result = evaluate_policy(policy.module, env, args.episodes, video_path=args.video, seed=seed)
        finally:
            env.close()
    finally:
        if lock is not None:
            lock.release()
    source = f", {policy.path.name} (step {policy.step})" if policy.path is not None else ""
    print(
        f"{config.task}: {result['mean']:.1f} ± {result['std']:.1f} over {args.episodes} episodes (seed {seed}){source}"
    )
    if args.video is not None:
        print(f"video: {args.video}")
    return 0


def configure_export(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="Run folder with checkpoints/ (or a checkpoint file).")
    p.add_argument(
        "-o",
        "--output",
        type=Path,
        metavar="FILE",
        help="File to write (default: RUN_DIR/actor.pt2, or RUN_DIR/actor.ts with --format torchscript).",
    )
    p.add_argument(
        "--format",
        choices=("export", "torchscript"),
        default="export",
        help="torch.export program (default; load with torch.export.load(FILE).module()) or "
        "TorchScript (torch.jit.load(FILE)).",
    )
    _add_checkpoint_argument(p)


def run_export(args: argparse.Namespace) -> int:
    from td3_rl.trainers import policy as policies
    from td3_rl.trainers.export import export_policy

    if args.output is not None:
        check_output_file(args.output, "--output")
    with user_errors(FileNotFoundError, ValueError, OSError):
        policy = policies.load_policy(args.run_dir, args.checkpoint)
        folder = args.run_dir if args.run_dir.is_dir() else args.run_dir.parent
        out = args.output or folder / ("actor.pt2" if args.format == "export" else "actor.ts")
        export_policy(policy, out, format=args.format)
    load = "torch.export.load(FILE).module()" if args.format == "export" else "torch.jit.load(FILE)"
    print(
        f"wrote {out}: {policy.config.task} actor of {policy.path.name} (step {policy.step}), "
        f"float32 observations [batch, {policy.obs_dim}] -> actions [batch, {policy.act_dim}]; load with {load}"
    )
    return 0
