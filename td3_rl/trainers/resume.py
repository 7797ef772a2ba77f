"""The resume policy: what a run folder holds decides between a fresh start, a resume
and a refusal, before anything is written; a resume loads the checkpoint into the new pieces.

:data:`RUNTIME_FIELDS` (the :class:`~td3_rl.trainers.config.RunSettings`) may change
freely on resume; :data:`OVERRIDABLE_FIELDS` (the
:class:`~td3_rl.trainers.config.Hyperparameters`) only when named (``allow_changes`` /
``--override``); a change of any other field (the
:class:`~td3_rl.trainers.config.RunIdentity`) is refused with :class:`ConfigMismatchError`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import warnings
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torchrl.trainers import Trainer

from td3_rl._fast import mkl_kernels
from td3_rl._fast.collector import collector_carrier
from td3_rl.envs.state import restore_env_state
from td3_rl.errors import TD3RLError
from td3_rl.run_folder.atomic import remove_temp_files
from td3_rl.run_folder.csv_rows import truncate_csv
from td3_rl.run_folder.lock import RunLock
from td3_rl.run_folder.state import check_not_a_sweep, check_writable_folder, clear_outputs, folder_state
from td3_rl.trainers import checkpoint as ckpt
from td3_rl.trainers.config import Hyperparameters, RunSettings, TD3Config, read_config_file
from td3_rl.trainers.run import EnvFactory, RunSetupError, TD3Run

__all__ = [
    "RUNTIME_FIELDS",
    "OVERRIDABLE_FIELDS",
    "ConfigMismatchError",
    "RunPlan",
    "abandon",
    "prepare_run_dir",
    "check_env_builder",
    "check_total_steps",
    "clean_run_dir",
    "restore",
    "run_config",
]

# What a resume may change follows from the config's groups (td3_rl.trainers.config).
RUNTIME_FIELDS = tuple(f.name for f in dataclasses.fields(RunSettings))  # freely: no number of the training moves
OVERRIDABLE_FIELDS = tuple(f.name for f in dataclasses.fields(Hyperparameters))  # when named (allow_changes)


class ConfigMismatchError(TD3RLError, ValueError):
    """``resume=True`` with a config that differs from the run folder's."""


def config_diff(saved: TD3Config, given: TD3Config, allowed: Collection[str] = ()) -> list[str]:
    a, b = saved.to_dict(), given.to_dict()
    return [
        f"{k}: saved {a[k]!r}, given {b[k]!r}"
        for k in a
        if k not in RUNTIME_FIELDS and k not in allowed and a[k] != b.get(k)
    ]


def mismatch_error(what: str, diffs: list[str]) -> ConfigMismatchError:
    names = [d.split(":", 1)[0] for d in diffs]
    changeable = [f for f in names if f in OVERRIDABLE_FIELDS]
    hint = (
        f"; to change {', '.join(changeable)} on resume, name it: --override {changeable[0]}=VALUE "
        f"(allow_changes=({changeable[0]!r},))"
        if changeable
        else ""
    )
    fixed = [f for f in names if f not in OVERRIDABLE_FIELDS]
    if fixed:
        hint += f"; {', '.join(fixed)} cannot change on resume: start a new run (another run_dir)"
    return ConfigMismatchError(f"cannot resume {what} with a different config: " + "; ".join(diffs) + hint)


def check_allow_changes(allow_changes: Collection[str]) -> tuple[str, ...]:
    """The field names of ``allow_changes`` (one name or several), each one a resume may change."""
    if isinstance(allow_changes, str):  # one name, not its letters
        allow_changes = (allow_changes,)
    allowed = tuple(dict.fromkeys(str(a).replace("-", "_") for a in allow_changes))
    for name in allowed:
        if name not in TD3Config.__dataclass_fields__:
            raise RunSetupError(f"cannot override {name!r}: not a config field")
        if name not in OVERRIDABLE_FIELDS and name not in RUNTIME_FIELDS:
            raise RunSetupError(
                f"{name} cannot change on resume: the saved networks, buffer or env depend on it "
                f"(overridable: {', '.join(OVERRIDABLE_FIELDS)}); start a new run instead"
            )
    return allowed


def _candidates(run_dir: Path, checkpoint: str | Path | int | None) -> list[Path]:
    """The checkpoints a resume would start from, newest last (none found: ``[]``)."""
    try:
        return [ckpt.find_checkpoint(run_dir, checkpoint)] if checkpoint is not None else ckpt.list_checkpoints(run_dir)
    except FileNotFoundError:  # reported where the checkpoint is loaded
        return []


def check_total_steps(cfg: TD3Config, checkpoint: str | Path | int | None = None, step: int | None = None) -> None:
    """Refuse a resume whose ``total_steps`` lies below the step it would resume from.

    Training cannot go back, so such a resume could only end at once. Checked before
    :meth:`TD3Config.validate`, whose own checks against ``total_steps`` (the random
    start steps) would hide the real mistake.

    ``checkpoint`` names the checkpoint resumed from (``None``: the newest), ``step`` its
    step where known (else read from the checkpoint's name); no ``cfg.resume``, no check.
    """
    if not cfg.resume or not isinstance(cfg.total_steps, int):  # a bad value is validate()'s to report
        return
    run_dir = cfg.resolved_run_dir
    if step is None:
        step = _resume_step(_candidates(run_dir, checkpoint), cfg.total_steps)
    if step is not None and cfg.total_steps < step:
        raise RunSetupError(
            f"run {run_dir} is already at step {step}; total_steps {cfg.total_steps} would end before it "
            f"and training cannot go back: give total_steps >= {step} (--total-steps {step} stops where it is), "
            "resume from an earlier checkpoint (--from) or start a new run (nothing was changed)"
        )


def _resume_step(files: list[Path], total_steps: int) -> int | None:
    """The step of the newest of ``files`` that passes its CRC check (the one a resume would load).

    Only a checkpoint beyond ``total_steps`` is checked, since only it could make a refusal:
    the load checks the others anyway, and a buffer makes a check cost a whole read.
    """
    for path in reversed(files):
        step = ckpt.checkpoint_step_of(path)
        if step is not None and step <= total_steps:
            return step
        try:
            ckpt.verify_checkpoint(path)
        except ckpt.CheckpointError:
            continue
        return step
    return None


def _checkpoint_config(run_dir: Path, checkpoint: str | Path | int | None) -> tuple[dict[str, Any], Path] | None:
    """The config dict saved in the checkpoint a resume would start from, and that checkpoint.

    Read memory-mapped, so the networks and a saved replay buffer are not read; a
    damaged newest checkpoint gives way to the one before, as in a resume.
    """
    for path in reversed(_candidates(run_dir, checkpoint)):
        try:
            payload = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
        except Exception:  # noqa: BLE001 - damaged: the resume itself reports it and falls back
            continue
        if isinstance(payload, dict) and isinstance(payload.get("config"), dict):
            return payload["config"], path
    return None


def run_config(run_dir: str | Path, checkpoint: str | Path | int | None = None) -> TD3Config | None:
    """The saved config a resume of ``run_dir`` starts from (``None``: the folder holds none).

    That is ``config.json``; where it lacks fields the checkpoint's config has (or is
    gone), they come from the checkpoint resumed from, with a warning, never from the
    defaults. Fields neither has predate them, and take their defaults.

    Raises:
        ConfigFileError: config.json is not a valid config.
    """
    run_dir = Path(run_dir)
    path = run_dir / "config.json"
    have = _fields_on_file(path)
    found = _checkpoint_config(run_dir, checkpoint) if ckpt.list_checkpoints(run_dir) else None
    if found is None:
        return None if have is None else TD3Config.from_dict(have, source=path)
    saved, source = found
    missing = sorted(set(saved) - set(have or {}))
    if missing:
        what = "is missing" if have is None else f"lacks {', '.join(missing)}"
        warnings.warn(f"{path} {what}: taken from the config saved in {source}", stacklevel=2)
    return TD3Config.from_dict({**saved, **(have or {})}, source=path)


def _fields_on_file(path: Path) -> dict[str, Any] | None:
    """The fields a config file itself holds (not those its reading fills in), checked; ``None``: no file."""
    if not path.is_file():
        return None
    data = read_config_file(path)
    values = TD3Config.from_dict(data, source=path).to_dict()
    return {k: values[k] for k in data}


@dataclass
class RunPlan:
    """What :func:`prepare_run_dir` decided: the checkpoint to resume and what to clear."""

    run_dir: Path
    lock: RunLock
    payload: dict[str, Any] | None = None
    clear: str | None = None  # why the folder's outputs are cleared before starting, if they are
    changed: tuple[str, ...] = ()  # overridden fields whose value differs from the checkpoint's
    chosen: bool = False  # the checkpoint was named (`checkpoint=`), not the newest good one
    created: bool = False  # this start created the folder (a failed start removes it again)


def _check_arguments(
    cfg: TD3Config, overwrite: bool, checkpoint: str | Path | int | None, allow_changes: Collection[str]
) -> tuple[str, ...]:
    """Refuse clashing arguments; return the fields a resume may change."""
    allowed = check_allow_changes(allow_changes)
    if overwrite and cfg.resume:
        raise RunSetupError("overwrite and resume clash: overwrite starts the run afresh, resume continues it")
    if checkpoint is not None and not cfg.resume:
        raise RunSetupError("a checkpoint to resume from (--from) needs resume=True (--resume)")
    if allowed and not cfg.resume:
        raise RunSetupError("allow_changes (--override) applies to resume=True (--resume); a fresh run takes any value")
    return allowed


def _fresh_start(run_dir: Path, state: str, overwrite: bool) -> str | None:
    """Why a fresh start clears the folder's outputs (``None``: nothing to clear); a saved run needs ``overwrite``."""
    if state == "saved" and not overwrite:
        raise FileExistsError(
            f"run folder {run_dir} already holds a run; pass resume=True (--resume) to continue it, "
            "overwrite=True (--overwrite) to replace it, or choose another run_dir (nothing was changed)"
        )
    if state == "saved":
        return "overwriting the run it held (overwrite)"
    return "its earlier run stopped before writing a checkpoint: starting afresh" if state == "unsaved" else None


def prepare_run_dir(
    cfg: TD3Config,
    *,
    overwrite: bool = False,
    checkpoint: str | Path | int | None = None,
    allow_changes: Collection[str] = (),
) -> RunPlan:
    """Check the run folder against ``resume``, lock it, pick the checkpoint to resume.

    Nothing is written before every check passed, except the lock file.
    """
    run_dir = cfg.resolved_run_dir
    allowed = _check_arguments(cfg, overwrite, checkpoint, allow_changes)
    check_writable_folder(run_dir)
    check_not_a_sweep(run_dir)
    if cfg.resume and folder_state(run_dir) in ("absent", "empty"):
        raise FileNotFoundError(f"cannot resume: {run_dir / 'config.json'} does not exist (no run in {run_dir})")
    created = not run_dir.exists()
    run_dir.mkdir(parents=True, exist_ok=True)
    lock = RunLock(run_dir).acquire()
    try:
        plan = RunPlan(run_dir, lock, created=created)
        state = folder_state(run_dir)  # again, now that no one else writes here
        if not cfg.resume:
            plan.clear = _fresh_start(run_dir, state, overwrite)
            return plan
        on_file = _fields_on_file(run_dir / "config.json")  # a field it lacks is the checkpoint's to say
        if on_file is not None:
            diffs = [d for d in config_diff(TD3Config(**on_file), cfg, allowed) if d.split(":")[0] in on_file]
            if diffs and state == "saved":
                raise mismatch_error(str(run_dir), diffs)
        if state == "unsaved":
            plan.clear = "it holds no checkpoint (its run stopped before the first): starting from step 0"
            return plan
        if checkpoint is not None:
            path = _own_checkpoint(run_dir, ckpt.find_checkpoint(run_dir, checkpoint))
            payload = ckpt.load_checkpoint(path)
        else:
            payload = ckpt.load_latest(run_dir)
        check_total_steps(cfg, step=int(payload["step"]))
        saved = TD3Config.from_dict(payload["config"], source=payload["path"])
        diffs = config_diff(saved, cfg, allowed)
        if diffs:
            raise mismatch_error(f"from checkpoint {payload['path']}", diffs)
        plan.payload, plan.chosen = payload, checkpoint is not None
        plan.changed = tuple(k for k in allowed if getattr(saved, k) != getattr(cfg, k))
        return plan
    except BaseException:
        lock.release()
        raise


def _own_checkpoint(run_dir: Path, path: Path) -> Path:
    """``path``, if it is one of the run's current checkpoints: a file set aside in ``abandoned/``
    (or another run's) belongs to another branch, whose rows and checkpoints would mix with these."""
    if path.resolve().parent != ckpt.checkpoint_dir(run_dir).resolve():
        raise RunSetupError(
            f"{path} is not one of the checkpoints of {run_dir} (those in {ckpt.checkpoint_dir(run_dir)}): "
            "a run resumes only from its current checkpoints, since the rows and checkpoints of another "
            "branch would mix with them (nothing was changed)"
        )
    return path


def abandon(plan: RunPlan) -> None:
    """Let go of a run that failed to start; a folder this start created is removed again.

    Its outputs and lock file are deleted while the lock is still held, so no
    other writer can have started in it.
    """
    if plan.created:
        with contextlib.suppress(OSError):
            clear_outputs(plan.run_dir)
            plan.lock.path.unlink()
    plan.lock.release()
    if plan.created:
        with contextlib.suppress(OSError):  # not empty: someone else's files, kept
            plan.run_dir.rmdir()


def check_env_builder(plan: RunPlan, create_env_fn: EnvFactory | None) -> None:
    """Refuse to resume a run trained on a ``create_env_fn`` env on ``make_env(task)`` instead."""
    if plan.payload is None or create_env_fn is not None:
        return
    builder = ckpt.env_builder_of(plan.payload)
    if builder != ckpt.DEFAULT_ENV_BUILDER:
        raise RunSetupError(
            f"{plan.payload.get('path')} was trained on the envs of create_env_fn={builder}: resume it in Python "
            "with the same create_env_fn, build_trainer(config, create_env_fn=...) (nothing was changed)"
        )


def clean_run_dir(plan: RunPlan) -> None:
    """The writes of a start, all checks passed: stale temporary files, a cleared or branched folder."""
    run_dir = plan.run_dir
    remove_temp_files(run_dir)
    if plan.clear is not None:
        removed = clear_outputs(run_dir)
        if removed:
            warnings.warn(f"run folder {run_dir}: {plan.clear}", stacklevel=4)
    if plan.payload is not None:
        step = int(plan.payload["step"])
        # Rows logged after the checkpoint belong to the lost or abandoned part of the run; the
        # resumed run logs its own (also when it has nothing left to train).
        truncate_csv(run_dir / "evaluations.csv", step, has_header=True)
        for scalar_file in (run_dir / "logs" / "scalars").glob("*.csv"):
            truncate_csv(scalar_file, step, has_header=False)
        moved = ckpt.set_aside_newer(run_dir, step)
        # Without `checkpoint`, the newer ones were damaged (load_latest's warning named them)
        # or a best.pt of the steps a kill lost.
        if moved and plan.chosen:
            warnings.warn(
                f"resuming {run_dir} from {Path(plan.payload['path']).name}: what is newer moved to "
                f"{moved[0].parent}: {', '.join(p.name for p in moved)}",
                stacklevel=4,
            )


def apply_changes(run: TD3Run, trainer: Trainer, changed: Collection[str]) -> None:
    """Put overridden settings back on the pieces whose loaded state carries the saved value.

    Everything else of :data:`OVERRIDABLE_FIELDS` is read from the config when the
    pieces are built, and no checkpoint state overrides it.
    """
    cfg = run.config
    if "lr_critic" in changed:
        for group in run.hook.critic_optimizer.param_groups:
            group["lr"] = cfg.lr_critic
    if "lr_actor" in changed:
        for group in run.hook.actor_optimizer.param_groups:
            group["lr"] = cfg.lr_actor
    if "tau" in changed:
        run.updater.tau = cfg.tau
    if "gamma" in changed:
        with torch.no_grad():
            run.loss._value_estimator.gamma.fill_(cfg.gamma)
    if "batch_size" in changed:
        run.replay_buffer._batch_size = cfg.batch_size
    if "priority_beta" in changed and hasattr(run.replay_buffer.sampler, "_beta"):
        run.replay_buffer.sampler._beta = cfg.priority_beta


def restore(trainer: Trainer, run: TD3Run, payload: dict[str, Any], changed: Collection[str] = ()) -> None:
    """Load a checkpoint into freshly built pieces (RNG states last), then the overridden settings."""
    try:
        run.loss.load_state_dict(payload["loss"])
        hook_state = payload["hook"]
        if "policy_delay" in changed:  # the delay phase (num_updates) carries on under the new delay
            hook_state = {**hook_state, "policy_delay": run.hook.policy_delay}
        run.hook.load_state_dict(hook_state)
        if payload.get("collector") is not None:
            run.collector.load_state_dict(payload["collector"])
        counters = payload.get("trainer") or {}
        trainer.collected_frames = int(counters.get("collected_frames", payload["step"]))
        trainer._optim_count = int(counters.get("optim_count", run.hook.num_updates))
        if payload.get("replay_buffer") is not None:
            ckpt.load_buffer_state(run.replay_buffer, payload["replay_buffer"])
        elif int(payload["step"]) > 0:
            warnings.warn(
                f"{payload.get('path')} holds no replay buffer (it was written with save_buffer=False): "
                "training resumes from an empty buffer, so the first updates see only new transitions; "
                "pass save_buffer=True (--save-buffer) for an exact resume",
                stacklevel=4,  # build_trainer
            )
    except (KeyError, RuntimeError, ValueError, TypeError) as err:
        raise ckpt.CheckpointError(f"checkpoint {payload.get('path')} does not fit this run: {err}") from err
    _warn_if_kernels_changed(payload)
    carrier = collector_carrier(run.collector)
    run.exact_resume = restore_env_state(run.env, payload.get("env"), carrier)
    if not run.exact_resume:
        run.collector.reset()  # a fresh episode, drawn from the restored env RNG
    evaluation = payload.get("evaluation") or {}
    run.last_eval_step = int(evaluation.get("last_eval_step", -1))
    run.last_eval = evaluation.get("last_eval")
    run.best_eval_mean = float(evaluation.get("best_eval_mean", -math.inf))
    run.best_eval_step = int(evaluation.get("best_eval_step", -1))
    run.last_checkpoint, run.last_checkpoint_step = payload["path"], int(payload["step"])
    run.resumed_from = payload["path"]
    apply_changes(run, trainer, changed)
    ckpt.set_rng_state(payload["rng"])


def _warn_if_kernels_changed(payload: dict[str, Any]) -> None:
    """A resume on other MKL kernels than the checkpoint's continues, with other float rounding."""
    saved = bool(payload.get("mkl_avx2", False))  # checkpoints without the record predate the AVX2 kernels
    if saved != mkl_kernels.active():
        name = {True: "MKL's AVX2 kernels", False: "MKL's own kernels"}
        warnings.warn(
            f"{payload.get('path')} was written with {name[saved]} and this process runs {name[not saved]}: "
            f"training continues, but its floats no longer match an uninterrupted run's; set {mkl_kernels.ENV}="
            f"{'auto' if saved else 'off'} before starting for an exact resume",
            stacklevel=5,  # build_trainer, as restore()'s own warnings
        )
