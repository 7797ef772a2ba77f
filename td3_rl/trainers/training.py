"""Assemble a TD3 run as a TorchRL ``Trainer`` and run it.

:func:`build_trainer` checks the config, the task and the run folder, locks the folder,
and returns a ``torchrl.trainers.Trainer`` whose pieces are on ``trainer.td3``
(a :class:`TD3Run`; docs/trainer.md lists its hooks): register your own hooks, then
``trainer.train()``. :func:`train` is ``build_trainer`` + ``trainer.train()`` + a summary;
under it SIGINT/SIGTERM stop at a batch boundary with an interrupt checkpoint, and an error
that stops training says where and what was kept (docs/reliability.md).

Example (a few hundred steps of Pendulum; a real run uses a recipe):
    >>> import tempfile
    >>> from td3_rl.trainers.config import TD3Config
    >>> cfg = TD3Config(task="Pendulum-v1", total_steps=200, init_random_steps=100,
    ...                 hidden_sizes=(32, 32), batch_size=32, eval_every=0,
    ...                 eval_episodes=1, progress=False, threads=1, run_dir=tempfile.mkdtemp())
    >>> summary = train(cfg)
    >>> summary["steps"], sorted(summary)
    (200, ['final_eval_mean', 'final_eval_std', 'run_dir', 'steps'])
"""

from __future__ import annotations

import contextlib
import inspect
import warnings
from collections.abc import Callable, Collection, Iterator
from pathlib import Path
from typing import Any

import torch
from torchrl.envs import EnvBase
from torchrl.trainers import Trainer

from td3_rl.envs.render import RenderError, check_rendering
from td3_rl.envs.tasks import resolve_env_id
from td3_rl.errors import first_line
from td3_rl.run_folder.signals import GracefulStop, exit_code
from td3_rl.trainers import checkpoint as ckpt
from td3_rl.trainers.assembly import Builders, build
from td3_rl.trainers.config import TD3Config
from td3_rl.trainers.health import DivergenceError
from td3_rl.trainers.hook import NonFiniteLossError
from td3_rl.trainers.loggers import check_logger
from td3_rl.trainers.resume import (
    OVERRIDABLE_FIELDS,
    RUNTIME_FIELDS,
    ConfigMismatchError,
    abandon,
    check_env_builder,
    check_total_steps,
    prepare_run_dir,
)
from td3_rl.trainers.run import EVAL_SEED_OFFSET, EnvFactory, NetworkBuilder, RunSetupError, TD3Run

__all__ = [
    "TD3Run",
    "build_trainer",
    "train",
    "ConfigMismatchError",
    "RunSetupError",
    "TrainingInterrupted",
    "DivergenceError",
    "EVAL_SEED_OFFSET",
    "RUNTIME_FIELDS",
    "OVERRIDABLE_FIELDS",
    "EnvFactory",
    "NetworkBuilder",
]


class TrainingInterrupted(KeyboardInterrupt):
    """Training stopped on a signal (or Ctrl-C); the message says what was kept.

    ``exit_code`` is the process status that reports it (130 for SIGINT, 143 for SIGTERM),
    ``checkpoint`` the one to resume from (``None`` when none was written).
    """

    def __init__(self, message: str, *, signum: int | None = None, checkpoint: str | None = None) -> None:
        super().__init__(message)
        self.exit_code = exit_code(signum)
        self.checkpoint = checkpoint


def build_trainer(
    config: TD3Config,
    *,
    create_env_fn: EnvFactory | None = None,
    actor_fn: NetworkBuilder | None = None,
    critic_fn: NetworkBuilder | None = None,
    overwrite: bool = False,
    checkpoint: str | Path | int | None = None,
    allow_changes: Collection[str] = (),
) -> Trainer:
    """Build the whole TD3 run as a ``torchrl.trainers.Trainer`` (nothing runs yet).

    Nothing is written before the config, the task and the run folder are checked and the
    folder locked; with ``config.resume`` its newest good checkpoint (or ``checkpoint``) is loaded.

    Args:
        config: the run's settings.
        create_env_fn: builds one unbatched TorchRL env without arguments, as TorchRL's
            ``create_env_fn``, for the training envs and the evaluation env. Default:
            ``make_env(config.task)``.
        actor_fn, critic_fn: ``fn(env, config)`` builds the actor (writing ``"action"``) or
            one critic (to ``"state_action_value"``); ``env`` is one env of the run, for its
            specs. Default: td3_rl's MLPs of ``config.hidden_sizes``.
        overwrite: a fresh run may replace the saved run in ``run_dir``.
        checkpoint: with ``resume``, the checkpoint to continue from (a step, ``"step_300"``,
            a path); newer checkpoints move to ``checkpoints/abandoned/``.
        allow_changes: with ``resume``, fields of :data:`OVERRIDABLE_FIELDS` that may differ
            from the checkpoint's config.

    Raises:
        ValueError: an invalid config value, an unknown task, clashing arguments, an
            unusable run folder (:class:`~td3_rl.run_folder.state.RunFolderError`) or
            ``video`` where the task cannot be rendered.
        FileExistsError: a fresh run into a saved one, without ``overwrite``.
        FileNotFoundError: ``resume`` without a run in the folder, or an unknown ``checkpoint``.
        ConfigMismatchError: ``resume`` with a config that differs from the run's.
        td3_rl.run_folder.lock.RunLockedError: another process writes into the folder.
        td3_rl.trainers.checkpoint.CheckpointError: every checkpoint is damaged or foreign.
        ImportError: the logger's package is missing.
    """
    builders = Builders(create_env_fn, actor_fn, critic_fn)
    _check_inputs(config, builders, checkpoint)
    plan = prepare_run_dir(config, overwrite=overwrite, checkpoint=checkpoint, allow_changes=allow_changes)
    try:
        check_env_builder(plan, create_env_fn)
        return build(config, plan, builders)
    except BaseException:
        abandon(plan)
        raise


def _check_inputs(cfg: TD3Config, builders: Builders, checkpoint: str | Path | int | None) -> None:
    """Refuse a bad config, builders that are not callables and settings they cannot serve."""
    if not isinstance(cfg, TD3Config):
        raise TypeError(f"config must be a TD3Config, got {type(cfg).__name__}")
    check_total_steps(cfg, checkpoint)
    cfg.validate()
    create_env_fn = builders.create_env_fn
    if create_env_fn is None:
        resolve_env_id(cfg.task)  # unknown task: fail before touching the disk
        if cfg.video:  # a renderer that fails would otherwise be found only after the whole run
            try:
                check_rendering(cfg.task)
            except (ImportError, RenderError) as err:
                raise RunSetupError(f"video=True, but no video can be recorded here: {err}") from err
    else:
        if isinstance(create_env_fn, EnvBase) or not callable(create_env_fn):
            raise TypeError(
                f"create_env_fn must be a callable that builds a TorchRL env, got {type(create_env_fn).__name__}: "
                "a run builds several envs (training and evaluation), e.g. create_env_fn=lambda: make_env(...)"
            )
        if cfg.video:
            raise RunSetupError(
                "video=True records an episode of make_env(task, render=True); with create_env_fn, record "
                "one yourself: td3_rl.evaluate_policy(policy, env, 1, video_path=...) on an env that renders"
            )
    for name, fn in (("actor_fn", builders.actor_fn), ("critic_fn", builders.critic_fn)):
        if fn is not None and not callable(fn):
            raise TypeError(f"{name} must be a callable (env, config) -> TensorDictModule, got {fn!r}")
    check_logger(cfg)


def _newest_checkpoint(run_dir: Path) -> str:
    files = ckpt.list_checkpoints(run_dir)
    return str(files[-1]) if files else "none (no checkpoint was written yet; a new start begins at step 0)"


def _takes_build_options(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Show ``fn(config, **options)`` with :func:`build_trainer`'s parameters (``help()``, IDEs)."""
    fn.__signature__ = inspect.signature(fn).replace(
        parameters=list(inspect.signature(build_trainer).parameters.values())
    )
    return fn


@_takes_build_options
def train(config: TD3Config, **options: Any) -> dict[str, Any]:
    """Train TD3 as ``config`` says; the options and errors are those of :func:`build_trainer`.

    Returns:
        ``{"final_eval_mean", "final_eval_std", "run_dir", "steps"}``.

    Raises:
        NonFiniteLossError, DivergenceError: training diverged; nothing of it was saved
            (the message names the last good checkpoint).
        td3_rl.trainers.checkpoint.CheckpointWriteError: a checkpoint could not be written.
        TrainingInterrupted: a signal stopped the run (after writing a checkpoint, unless a
            second signal aborted at once).
    """
    threads = torch.get_num_threads()  # config.threads is for this run only
    with GracefulStop() as stop:
        try:
            trainer = build_trainer(config, **options)
            run: TD3Run = trainer.td3
            run.stop = stop
            try:
                with _where_it_stopped(trainer, run, stop):
                    if trainer.collected_frames < trainer.total_frames:
                        trainer.train()
                    else:  # a resumed run that was already done
                        warnings.warn(
                            f"run {run.run_dir} is already at total_steps ({trainer.total_frames}): nothing was "
                            "trained; give a larger total_steps (--total-steps) to continue it",
                            stacklevel=2,
                        )
            finally:
                run.close()
        finally:
            torch.set_num_threads(threads)
    if run.interrupt_checkpoint is not None and trainer.collected_frames < trainer.total_frames:
        now = int(trainer.collected_frames)
        raise TrainingInterrupted(
            f"{stop.name}: stopped at env step {now}, after the batch in flight; checkpoint "
            f"{run.interrupt_checkpoint} written; continue with resume=True "
            f"(td3-rl train --run-dir {run.run_dir} --resume)",
            signum=stop.signum,
            checkpoint=run.interrupt_checkpoint,
        )
    ev = run.last_eval or {"mean": float("nan"), "std": float("nan")}
    return {
        "final_eval_mean": float(ev["mean"]),
        "final_eval_std": float(ev["std"]),
        "run_dir": str(run.run_dir),
        "steps": int(trainer.collected_frames),
    }


@contextlib.contextmanager
def _where_it_stopped(trainer: Trainer, run: TD3Run, stop: GracefulStop) -> Iterator[None]:
    """Add to an error that stopped training where it stopped and what was kept."""
    try:
        yield
    except (NonFiniteLossError, DivergenceError) as err:
        if not run.last_checkpoint:
            resume = "a new start in the same folder begins at step 0"
        elif run.env_builder != ckpt.DEFAULT_ENV_BUILDER:  # the CLI cannot rebuild the user's env
            resume = (
                f"train(config.replace(resume=True, lr_critic=...), create_env_fn=..., "
                f"checkpoint={str(run.last_checkpoint)!r}, allow_changes=['lr_critic']) from Python, "
                "with the same env factory and networks as this run"
            )
        else:
            resume = (
                f"td3-rl train --run-dir {run.run_dir} --resume --from {Path(run.last_checkpoint).stem} "
                "--override lr_critic=... (or another setting)"
            )
        raise type(err)(
            f"{err}. Training stopped at env step {trainer.collected_frames}; the last good checkpoint is "
            f"{run.last_checkpoint or 'none (no checkpoint was written yet)'}; continue with changed settings: "
            f"{resume}"
        ) from err
    except ckpt.CheckpointWriteError as err:
        raise ckpt.CheckpointWriteError(
            f"{err}. Training stopped at env step {trainer.collected_frames}; "
            f"the last checkpoint is {_newest_checkpoint(run.run_dir)}"
        ) from err
    except (MemoryError, RuntimeError) as err:
        text = str(err)
        if not isinstance(err, MemoryError) and "allocate" not in text and "out of memory" not in text:
            raise
        raise MemoryError(
            f"out of memory at env step {trainer.collected_frames} ({first_line(err)}); the last checkpoint is "
            f"{_newest_checkpoint(run.run_dir)}: resume with a smaller buffer_size, batch_size or network"
        ) from err
    except TrainingInterrupted:
        raise
    except KeyboardInterrupt as err:  # a second signal, or Ctrl-C outside the main thread's handler
        why = str(err) or "interrupted"
        raise TrainingInterrupted(
            f"{why} during the batch after env step {trainer.collected_frames}; nothing of that batch "
            f"was saved; kept: the last checkpoint, {_newest_checkpoint(run.run_dir)}; continue with "
            f"resume=True (td3-rl train --run-dir {run.run_dir} --resume)",
            signum=stop.signum,
        ) from None
