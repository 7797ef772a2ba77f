"""One typed, documented configuration for a TD3 run: :class:`TD3Config`, the fields of
:class:`RunIdentity`, :class:`Hyperparameters` and :class:`RunSettings` joined flat.

Each field's type says what it takes (pydantic checks it, ranges included), its
``metadata["help"]`` what it means; ``--help`` and ``help(TD3Config)`` show both.
Defaults follow the TD3 paper. Config files (JSON or YAML) are read strictly:

    >>> from td3_rl.trainers.config import TD3Config
    >>> TD3Config(task="Pendulum-v1", total_steps=2_000, init_random_steps=500).validate()
    >>> TD3Config(tau=1.5).validate()
    Traceback (most recent call last):
    ...
    ValueError: tau must lie in (0, 1], got 1.5
    >>> TD3Config.from_dict({"hidden_sizes": "64"}, source="my.json")
    Traceback (most recent call last):
    ...
    td3_rl.trainers.config_types.ConfigFileError: my.json: hidden_sizes must be a list of integers, got '64'
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import json
import textwrap
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

from annotated_types import Ge, Interval, MinLen
from pydantic import ConfigDict, TypeAdapter, ValidationError, with_config

from td3_rl.trainers.config_types import (
    FROM_FILE,
    MAX_COUNT,
    MAX_SEED,
    MAX_THREADS,
    MAX_UPDATES_PER_STEP,
    ConfigFileError,
    Count,
    Flag,
    Name,
    Number,
    Text,
    Widths,
    describe_error,
    is_yaml,
    read_config_file,
)
from td3_rl.trainers.resources import check_memory, device_problem

__all__ = [
    "TD3Config",
    "RunIdentity",
    "Hyperparameters",
    "RunSettings",
    "ConfigFileError",
    "device_problem",
    "read_config_file",
    "MAX_SEED",
    "MAX_COUNT",
    "MAX_THREADS",
    "MAX_UPDATES_PER_STEP",
]


def _f(default: Any, help: str, **kwargs: Any) -> Any:
    """A dataclass field with its help text (and ``must``: how its range errors read) attached."""
    return field(default=default, metadata={"help": help, **kwargs})


@dataclass
class RunIdentity:
    """What a run's networks, replay buffer and random streams are built from: fixed for the run's life."""

    task: Annotated[Text, MinLen(1)] = _f(
        "halfcheetah",
        "Task name from td3_rl.envs.tasks.TASKS (e.g. hopper) or any registered gymnasium id with a continuous Box action space.",
        must="be a non-empty task name",
    )
    seed: Annotated[Count, Interval(ge=0, le=MAX_SEED)] = _f(
        0,
        "Seed of torch, the training env, exploration and the replay sampler; the evaluation env uses seed + 10_000.",
        must="lie in [0, 2**32 - 1]",
    )
    num_envs: Annotated[Count, Interval(ge=1, le=MAX_THREADS)] = _f(
        1,
        "Training envs stepped together (TorchRL's batched envs, seeded seed, seed + 1, ...); frames_per_batch counts the steps of all of them and must be a multiple of num_envs.",
    )
    batched_env: Literal["serial", "parallel"] = _f(
        "serial",
        "How num_envs > 1 envs run: 'serial' (torchrl.envs.SerialEnv, in this process) or 'parallel' (torchrl.envs.ParallelEnv, one process each).",
    )
    hidden_sizes: Widths = _f(
        (400, 300), "Hidden layer widths of actor and critics (paper: 400 300).", must="be one or more positive widths"
    )
    num_critics: Annotated[Count, Ge(1)] = _f(
        2, "Number of critics; the target takes the min over all of them. 1 = no clipped double-Q (DDPG-style target)."
    )
    buffer_size: Count = _f(1_000_000, "Replay buffer capacity in transitions.")
    buffer_storage: Literal["memory", "memmap"] = _f(
        "memory",
        "Replay storage: 'memory' (LazyTensorStorage) or 'memmap' (LazyMemmapStorage on disk, under the run folder).",
    )
    prioritized: Flag = _f(False, "Prioritized experience replay (priorities from the critics' TD error).")
    priority_alpha: Annotated[Number, Ge(0)] = _f(0.6, "Prioritized replay exponent alpha (>= 0).")
    collector: Literal["lean", "torchrl"] = _f(
        "lean",
        "Collector: 'lean' (td3_rl._fast.collector.TransitionCollector, the fastest: used where it reproduces what TorchRL's Collector would collect, i.e. one gymnasium-backed env whose only transforms are make_env's; otherwise TorchRL's) or 'torchrl' (torchrl.collectors.Collector, always).",
    )


@dataclass
class Hyperparameters:
    """The algorithm's settings: a resume continues with a new value only where asked (``--override``)."""

    init_random_steps: Annotated[Count, Ge(0)] = _f(
        10_000,
        "Steps of uniform random actions before the policy acts (paper: 1e4 for HalfCheetah/Ant, 1e3 otherwise).",
    )
    frames_per_batch: Annotated[Count, Ge(1)] = _f(
        50,
        "Env steps collected between two rounds of updates; updates_per_step * frames_per_batch updates follow each round.",
    )
    updates_per_step: Annotated[Number, Interval(gt=0, le=MAX_UPDATES_PER_STEP)] = _f(
        1.0, "Gradient (critic) updates per environment step (UTD ratio); the paper uses 1."
    )
    lr_actor: Annotated[Number, Interval(gt=0)] = _f(1e-3, "Adam learning rate of the actor (paper: 1e-3).")
    lr_critic: Annotated[Number, Interval(gt=0)] = _f(1e-3, "Adam learning rate of the critics (paper: 1e-3).")
    batch_size: Annotated[Count, Ge(1)] = _f(100, "Transitions per gradient update (paper: 100).")
    gamma: Annotated[Number, Interval(ge=0, le=1)] = _f(0.99, "Discount factor, in [0, 1].")
    tau: Annotated[Number, Interval(gt=0, le=1)] = _f(
        0.005, "Soft target update rate, in (0, 1]: target <- tau * online + (1 - tau) * target."
    )
    policy_delay: Annotated[Count, Ge(1)] = _f(
        2, "The actor and the targets update every policy_delay-th critic update (paper: 2; 1 = no delay)."
    )
    policy_noise: Annotated[Number, Ge(0)] = _f(
        0.2, "Std of the target policy smoothing noise, in units of the action half-range (0 = no smoothing)."
    )
    noise_clip: Annotated[Number, Ge(0)] = _f(
        0.5, "Clip of the target smoothing noise, in units of the action half-range."
    )
    exploration_noise: Annotated[Number, Ge(0)] = _f(
        0.1, "Std of the Gaussian exploration noise, in units of the action half-range."
    )
    priority_beta: Annotated[Number, Ge(0)] = _f(0.4, "Prioritized replay importance-sampling exponent beta (>= 0).")
    matmul_dtype: Literal["float32", "bfloat16"] = _f(
        "float32",
        "Dtype of the hidden layers' matrix products in the updates: 'float32', or 'bfloat16' (AMX CPUs, GPUs; fp32 master weights, output layers, targets and losses; see docs/benchmarks.md for its speed and docs/results.md for its learning).",
    )


@dataclass
class RunSettings:
    """How the run is carried out and reported: changes no number of the training, so free on resume.

    flush_denormal moves no weight (tests/test_optim.py), manual_grads gives autograd's
    gradients up to rounding (tests/test_manual_grad.py), evaluations are reseeded.
    """

    total_steps: Annotated[Count, Ge(1)] = _f(1_000_000, "Environment steps to train for (the paper's budget is 1M).")
    eval_every: Annotated[Count, Ge(0)] = _f(5_000, "Evaluate every this many env steps (0 = only at the end).")
    eval_episodes: Annotated[Count, Ge(1)] = _f(10, "Deterministic episodes per evaluation (paper: 10).")
    logger: Literal["csv", "tensorboard", "wandb"] = _f("csv", "Logger backend: csv, tensorboard or wandb.")
    logger_project: Name = _f("", "W&B project the run logs to (logger wandb). Empty = td3_rl.")
    logger_name: Name = _f(
        "",
        "Name of the run in the logger: the W&B run, the TensorBoard run folder under logs/. Empty = <task>-seed<seed>, e.g. hopper-seed0.",
    )
    run_dir: Text = _f("", "Run folder (config, metrics, evaluations, checkpoints). Empty = runs/<task>/seed<seed>.")
    checkpoint_every: Annotated[Count, Ge(0)] = _f(
        50_000, "Write a checkpoint every this many env steps (0 = only at the end)."
    )
    save_buffer: Flag = _f(
        False,
        "Include the replay buffer in checkpoints (exact resume; the written rows only, about 250 bytes per HalfCheetah transition).",
    )
    resume: Flag = _f(False, "Continue the run found in run_dir from its latest checkpoint.")
    video: Flag = _f(False, "Record one deterministic episode to <run_dir>/final.mp4 at the end.")
    progress: Flag = _f(
        True,
        "Show a progress bar with steps/s and the latest evaluation return (in a terminal; a line a minute when the output goes to a file).",
    )
    device: Text = _f("cpu", "Torch device for the networks and updates (cpu, cuda, cuda:1, ...).")
    threads: Annotated[Count, Interval(ge=0, le=MAX_THREADS)] = _f(
        0,
        "torch threads for the run; 0 = chosen while training: all free cores or one, whichever "
        "runs the updates faster at the moment (only where both compute the same bits).",
    )
    flush_denormal: Flag = _f(
        True,
        "Flush subnormal floats to zero (FTZ/DAZ) while training, on every torch thread (td3_rl._fast.denormal.set_flush_denormal). Adam's moments of inactive units decay into the subnormal range, where many CPUs compute many times more slowly; values below 1.2e-38 become 0, which moves no weight (docs/benchmarks.md). Switched back off when training ends.",
    )
    manual_grads: Flag = _f(
        True,
        "Compute the update's gradients with td3_rl's hand-written backward passes (td3_rl._fast.manual_update) wherever the loss allows them, instead of autograd. The same gradients up to float rounding, and a faster update (docs/benchmarks.md); False: always autograd.",
    )


@with_config(ConfigDict(extra="forbid"))
@dataclass
class TD3Config(RunSettings, Hyperparameters, RunIdentity):
    """Everything that defines a TD3 training run: the fields of :class:`RunIdentity`,
    :class:`Hyperparameters` and :class:`RunSettings`, flat.

    Build one with keyword arguments (``TD3Config(task="hopper", seed=1)``), from a
    task's recipe settings (:meth:`for_task`) or from a JSON or YAML file (:meth:`load`);
    :meth:`validate` checks it. The ``Attributes`` below are generated from the help
    texts of ``td3-rl train --help``.
    """

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first field whose value is of the wrong type or out of range.

        Beyond each field's type it checks what would only fail later: fields that
        must agree, the device, and that the networks and replay buffer fit this
        machine's memory (or disk, for memmap storage) at the least they could take.
        """
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        try:
            _adapter().validate_python(values)
        except ValidationError as err:
            raise ValueError(describe_error(err, values, TD3Config)) from None
        for problem in (*_disagreements(self), device_problem(self.device)):
            if problem:
                raise ValueError(problem)
        check_memory(self)

    @classmethod
    def for_task(cls, task: str, **changes: Any) -> TD3Config:
        """The recipe settings of ``task``: the paper's defaults with the random start steps of
        the task table (:data:`td3_rl.envs.TASKS`; 1e3 for a gymnasium id outside it).

        Example:
            >>> TD3Config.for_task("halfcheetah").init_random_steps, TD3Config.for_task("walker2d").init_random_steps
            (10000, 1000)
            >>> TD3Config.for_task("HalfCheetah-v5").init_random_steps, TD3Config.for_task("Pendulum-v1").init_random_steps
            (10000, 1000)
        """
        from td3_rl.envs.tasks import TaskSpec, find_task

        spec = find_task(task)
        steps = spec.init_random_steps if spec is not None else TaskSpec.init_random_steps
        return cls(**{"task": task, "init_random_steps": steps, **changes})

    @property
    def resolved_run_dir(self) -> Path:
        """The run folder: ``run_dir`` or ``runs/<task>/seed<seed>``."""
        return Path(self.run_dir) if self.run_dir else Path("runs") / self.task / f"seed{self.seed}"

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict of every field."""
        return {**dataclasses.asdict(self), "hidden_sizes": list(self.hidden_sizes)}

    @classmethod
    def fill_defaults(cls, data: dict[str, Any]) -> dict[str, Any]:
        """``data`` with every field it lacks set to its default (JSON form, as :meth:`to_dict`):
        how a run or sweep written before a field existed is compared (it ran with the default).

        Example:
            >>> TD3Config.fill_defaults({"tau": 0.01})["matmul_dtype"]
            'float32'
        """
        return {**cls().to_dict(), **data}

    @classmethod
    def from_dict(cls, data: Any, *, source: str | Path | None = None) -> TD3Config:
        """A config from :meth:`to_dict` output or a parsed config file, strictly: each value of
        its field's type and range, no unknown keys; missing fields take their defaults.

        Raises:
            ConfigFileError: not a mapping, an unknown key, or a bad value; it names ``source``.
        """
        where = f"{source}: " if source is not None else ""
        if not isinstance(data, dict):
            kind = "YAML mapping" if is_yaml(source) else "JSON object"
            raise ConfigFileError(f"{where}a config must be a {kind} of fields, got a {type(data).__name__}")
        try:
            return _adapter().validate_python(data, context=FROM_FILE)
        except ValidationError as err:
            unknown = [str(e["loc"][0]) for e in err.errors() if e["type"] == "unexpected_keyword_argument"]
            problem = (
                f"unknown config fields: {', '.join(sorted(unknown))}"
                if unknown
                else describe_error(err, data, TD3Config)
            )
            raise ConfigFileError(where + problem) from None

    def save(self, path: str | Path) -> None:
        """Write the config, as YAML where ``path`` ends in ``.yaml``/``.yml``, else as JSON,
        atomically (a reader never sees half a file)."""
        from td3_rl.run_folder.atomic import write_text_atomic

        if is_yaml(path):
            import yaml

            text = yaml.safe_dump(self.to_dict(), sort_keys=True)
        else:
            text = json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n"
        write_text_atomic(Path(path), text)

    @classmethod
    def load(cls, path: str | Path) -> TD3Config:
        """Read a config file written by :meth:`save` or by hand, strictly (see :meth:`from_dict`).

        Raises:
            FileNotFoundError: no such file.
            ConfigFileError: a folder, unreadable, not JSON/YAML, or not a valid config.
        """
        return cls.from_dict(read_config_file(path), source=path)

    def replace(self, **changes: Any) -> TD3Config:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)


def _disagreements(cfg: TD3Config) -> list[str]:
    """Why fields that are each in range do not fit together."""
    per_batch = cfg.frames_per_batch * cfg.updates_per_step
    checks = [
        (
            # A resume may stop where it is (total_steps at its checkpoint), random phase or not.
            cfg.init_random_steps < cfg.total_steps or cfg.resume,
            f"init_random_steps ({cfg.init_random_steps}) must be below total_steps ({cfg.total_steps}): "
            "the policy would never act; lower init_random_steps or raise total_steps",
        ),
        (
            cfg.frames_per_batch % cfg.num_envs == 0,
            f"frames_per_batch ({cfg.frames_per_batch}) must be a multiple of num_envs ({cfg.num_envs}): "
            "each batch holds the same number of steps of every env",
        ),
        (
            round(per_batch) >= 1,
            f"frames_per_batch * updates_per_step = {per_batch:g} rounds to 0 updates per batch; "
            "raise frames_per_batch or updates_per_step",
        ),
        (
            cfg.buffer_size >= cfg.batch_size,
            f"buffer_size must be >= batch_size ({cfg.batch_size}), got {cfg.buffer_size}",
        ),
    ]
    return [message for ok, message in checks if not ok]


@functools.cache
def _adapter() -> TypeAdapter[TD3Config]:
    return TypeAdapter(TD3Config)


def _attributes_section(cls: type) -> str:
    """A Google-style ``Attributes:`` section of ``cls``'s fields: name, help text and default.

    Example:
        >>> print(_attributes_section(TD3Config).splitlines()[1])
            task: Task name from td3_rl.envs.tasks.TASKS (e.g. hopper) or any registered
    """
    lines = ["Attributes:"]
    for f in dataclasses.fields(cls):
        text = f"{f.name}: {f.metadata['help']} Default: {f.default!r}."
        wrap = {"break_on_hyphens": False, "break_long_words": False}  # keep "half-range" and paths whole
        lines += textwrap.wrap(text, 88, initial_indent="    ", subsequent_indent="        ", **wrap)
    return "\n".join(lines)


# help(TD3Config) lists every field's meaning, from the texts --help prints.
TD3Config.__doc__ = f"{inspect.cleandoc(TD3Config.__doc__ or '')}\n\n{_attributes_section(TD3Config)}\n"
