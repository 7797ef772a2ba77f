"""One typed, documented configuration for a TD3 run.

Every field carries its meaning in ``metadata["help"]``; the command line of the
recipes and of ``td3-rl train`` is generated from these fields, so ``--help``
always agrees with the defaults here.

Defaults follow the TD3 paper (Fujimoto et al., 2018) unless a comment says why not.

Example:
    >>> from td3_rl.trainers.config import TD3Config
    >>> cfg = TD3Config(task="Pendulum-v1", total_steps=2_000, init_random_steps=500)
    >>> cfg.validate()
    >>> cfg.policy_delay, cfg.tau
    (2, 0.005)
    >>> TD3Config(tau=1.5).validate()
    Traceback (most recent call last):
    ...
    ValueError: tau must lie in (0, 1], got 1.5

Config files are read strictly: every value must have its field's type (no
``"64"`` for a list of widths, no ``"false"`` for a flag, no ``16.7`` for an
integer) and unknown keys are refused, each error naming the file:

    >>> TD3Config.from_dict({"hidden_sizes": "64"}, source="my.json")
    Traceback (most recent call last):
    ...
    td3_rl.trainers.config.ConfigFileError: my.json: hidden_sizes must be a list of integers, got '64'
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import json
import math
import textwrap
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from td3_rl.errors import TD3RLError
from td3_rl.trainers.resources import check_memory, device_problem

__all__ = [
    "TD3Config",
    "ConfigFileError",
    "device_problem",
    "MAX_SEED",
    "MAX_COUNT",
    "MAX_THREADS",
    "MAX_UPDATES_PER_STEP",
]

MAX_SEED = 2**32 - 1  # seeds are 32-bit: numpy's legacy RNG takes no more
MAX_COUNT = 10**15  # any step count, size or interval beyond this is a typo, not a plan
MAX_THREADS = 1024
MAX_UPDATES_PER_STEP = 1000  # gradient updates per env step; high-UTD methods use 20, at most a few hundred


class ConfigFileError(TD3RLError, ValueError):
    """A config file or dict that cannot be read as a :class:`TD3Config` (the message names the file)."""


@functools.cache
def _hints() -> dict[str, Any]:
    return typing.get_type_hints(TD3Config)


def _kind(hint: Any) -> str:
    """``"bool"``, ``"int"``, ``"float"``, ``"str"`` or ``"ints"`` (a tuple of ints)."""
    if typing.get_origin(hint) is tuple:
        return "ints"
    return {bool: "bool", int: "int", float: "float", str: "str"}[hint]


def _type_error(name: str, kind: str, value: Any) -> str | None:
    """Why ``value`` does not fit a field of this kind (``None``: it fits)."""
    is_int = isinstance(value, int) and not isinstance(value, bool)
    if kind == "bool":
        ok = isinstance(value, bool)
        want = "true or false"
    elif kind == "int":
        ok, want = is_int, "an integer"
    elif kind == "float":
        ok = is_int or isinstance(value, float)
        want = "a number"
    elif kind == "str":
        ok, want = isinstance(value, str), "a string"
    else:
        ok = isinstance(value, (list, tuple)) and all(isinstance(v, int) and not isinstance(v, bool) for v in value)
        want = "a list of integers"
    return None if ok else f"{name} must be {want}, got {value!r}"


def _from_json(name: str, kind: str, value: Any) -> Any:
    """A JSON value as the field's type; an integral float (``1e6``) counts as an integer."""
    if kind == "int" and isinstance(value, float) and value.is_integer():
        value = int(value)
    if kind == "ints" and isinstance(value, list):
        value = [int(v) if isinstance(v, float) and v.is_integer() else v for v in value]
    error = _type_error(name, kind, value)
    if error:
        raise ValueError(error)
    if kind == "float":
        return float(value)
    return tuple(value) if kind == "ints" else value


def _name_problem(name: str) -> str | None:
    """Why ``name`` cannot name a logger's project or run (``None``: it can; empty takes the default)."""
    if len(name) > 128:
        return f"must be at most 128 characters, got {len(name)}"
    bad = sorted({ch for ch in name if ch in "/\\#?%:" or not ch.isprintable()})
    if bad or name.startswith("."):
        return f"must be a plain name (no {' '.join(map(repr, bad)) or 'leading .'}), got {name!r}"
    return None


def _f(default: Any, help: str, **kwargs: Any) -> Any:
    """A dataclass field with its help text attached."""
    if isinstance(default, (list, tuple, dict)):
        value = default
        return field(default_factory=lambda: type(value)(value), metadata={"help": help, **kwargs})
    return field(default=default, metadata={"help": help, **kwargs})


@dataclass
class TD3Config:
    """Everything that defines a TD3 training run.

    Build one with keyword arguments (``TD3Config(task="hopper", seed=1)``), from a
    task's recipe settings (:meth:`for_task`) or from a JSON file (:meth:`load`);
    :meth:`validate` checks it. The ``Attributes`` below are the fields, with their
    defaults, generated from the same help texts as ``td3-rl train --help``.
    """

    # --- task and budget ---------------------------------------------------
    task: str = _f(
        "halfcheetah",
        "Task name from td3_rl.envs.tasks.TASKS (e.g. hopper) or any registered gymnasium id with a continuous Box action space.",
    )
    seed: int = _f(
        0, "Seed of torch, the training env, exploration and the replay sampler; the evaluation env uses seed + 10_000."
    )
    total_steps: int = _f(1_000_000, "Environment steps to train for (the paper's budget is 1M).")
    init_random_steps: int = _f(
        10_000,
        "Steps of uniform random actions before the policy acts (paper: 1e4 for HalfCheetah/Ant, 1e3 otherwise).",
    )
    frames_per_batch: int = _f(
        50,
        "Env steps collected between two rounds of updates; updates_per_step * frames_per_batch updates follow each round.",
    )
    updates_per_step: float = _f(1.0, "Gradient (critic) updates per environment step (UTD ratio); the paper uses 1.")
    num_envs: int = _f(
        1,
        "Training envs stepped together (TorchRL's batched envs, seeded seed, seed + 1, ...); frames_per_batch counts the steps of all of them and must be a multiple of num_envs.",
    )
    batched_env: str = _f(
        "serial",
        "How num_envs > 1 envs run: 'serial' (torchrl.envs.SerialEnv, in this process) or 'parallel' (torchrl.envs.ParallelEnv, one process each).",
        choices=("serial", "parallel"),
    )

    # --- networks and optimisation -----------------------------------------
    hidden_sizes: tuple[int, ...] = _f((400, 300), "Hidden layer widths of actor and critics (paper: 400 300).")
    num_critics: int = _f(
        2, "Number of critics; the target takes the min over all of them. 1 = no clipped double-Q (DDPG-style target)."
    )
    lr_actor: float = _f(1e-3, "Adam learning rate of the actor (paper: 1e-3).")
    lr_critic: float = _f(1e-3, "Adam learning rate of the critics (paper: 1e-3).")
    batch_size: int = _f(100, "Transitions per gradient update (paper: 100).")
    buffer_size: int = _f(1_000_000, "Replay buffer capacity in transitions.")
    gamma: float = _f(0.99, "Discount factor, in [0, 1].")
    tau: float = _f(0.005, "Soft target update rate, in (0, 1]: target <- tau * online + (1 - tau) * target.")
    policy_delay: int = _f(
        2, "The actor and the targets update every policy_delay-th critic update (paper: 2; 1 = no delay)."
    )
    policy_noise: float = _f(
        0.2, "Std of the target policy smoothing noise, in units of the action half-range (0 = no smoothing)."
    )
    noise_clip: float = _f(0.5, "Clip of the target smoothing noise, in units of the action half-range.")
    exploration_noise: float = _f(0.1, "Std of the Gaussian exploration noise, in units of the action half-range.")

    # --- replay ------------------------------------------------------------
    buffer_storage: str = _f(
        "memory",
        "Replay storage: 'memory' (LazyTensorStorage) or 'memmap' (LazyMemmapStorage on disk, under the run folder).",
        choices=("memory", "memmap"),
    )
    prioritized: bool = _f(False, "Prioritized experience replay (priorities from the critics' TD error).")
    priority_alpha: float = _f(0.6, "Prioritized replay exponent alpha (>= 0).")
    priority_beta: float = _f(0.4, "Prioritized replay importance-sampling exponent beta (>= 0).")

    # --- evaluation, logging, checkpoints ----------------------------------
    eval_every: int = _f(5_000, "Evaluate every this many env steps (0 = only at the end).")
    eval_episodes: int = _f(10, "Deterministic episodes per evaluation (paper: 10).")
    logger: str = _f("csv", "Logger backend: csv, tensorboard or wandb.", choices=("csv", "tensorboard", "wandb"))
    logger_project: str = _f("", "W&B project the run logs to (logger wandb). Empty = td3_rl.")
    logger_name: str = _f(
        "",
        "Name of the run in the logger: the W&B run, the TensorBoard run folder under logs/. Empty = <task>-seed<seed>, e.g. hopper-seed0.",
    )
    run_dir: str = _f("", "Run folder (config, metrics, evaluations, checkpoints). Empty = runs/<task>/seed<seed>.")
    checkpoint_every: int = _f(50_000, "Write a checkpoint every this many env steps (0 = only at the end).")
    save_buffer: bool = _f(
        False,
        "Include the replay buffer in checkpoints (exact resume; the written rows only, about 250 bytes per HalfCheetah transition).",
    )
    resume: bool = _f(False, "Continue the run found in run_dir from its latest checkpoint.")
    video: bool = _f(False, "Record one deterministic episode to <run_dir>/final.mp4 at the end.")
    progress: bool = _f(
        True,
        "Show a progress bar with steps/s and the latest evaluation return (in a terminal; a line a minute when the output goes to a file).",
    )

    # --- compute -----------------------------------------------------------
    device: str = _f("cpu", "Torch device for the networks and updates (cpu, cuda, cuda:1, ...).")
    threads: int = _f(
        0,
        "torch threads for the run; 0 = chosen while training: all free cores or one, whichever "
        "runs the updates faster at the moment (only where both compute the same bits).",
    )
    matmul_dtype: str = _f(
        "float32",
        "Dtype of the hidden layers' matrix products in the updates: 'float32', or 'bfloat16' (AMX CPUs, GPUs; fp32 master weights, output layers, targets and losses; see docs/benchmarks.md for its speed and docs/results.md for its learning).",
        choices=("float32", "bfloat16"),
    )
    flush_denormal: bool = _f(
        True,
        "Flush subnormal floats to zero (FTZ/DAZ) while training, on every torch thread (td3_rl._fast.denormal.set_flush_denormal). Adam's moments of inactive units decay into the subnormal range, where many CPUs compute many times more slowly; values below 1.2e-38 become 0, which moves no weight (docs/benchmarks.md). Switched back off when training ends.",
    )
    manual_grads: bool = _f(
        True,
        "Compute the update's gradients with td3_rl's hand-written backward passes (td3_rl._fast.manual_update) wherever the loss allows them, instead of autograd. The same gradients up to float rounding, and a faster update (docs/benchmarks.md); False: always autograd.",
    )
    collector: str = _f(
        "lean",
        "Collector: 'lean' (td3_rl._fast.collector.TransitionCollector, the fastest: used where it reproduces what TorchRL's Collector would collect, i.e. one gymnasium-backed env whose only transforms are make_env's; otherwise TorchRL's) or 'torchrl' (torchrl.collectors.Collector, always).",
        choices=("lean", "torchrl"),
    )

    # ------------------------------------------------------------------------
    def validate(self) -> None:
        """Raise ``ValueError`` naming the first field whose value is of the wrong type or out of range.

        Beyond each field's range it checks what would only fail later: the
        device exists, ``frames_per_batch * updates_per_step`` gives at least one
        update, and the networks and replay buffer fit this machine's memory (or
        disk, for memmap storage) at the least they could take.
        """

        def need(ok: bool, msg: str) -> None:
            if not ok:
                raise ValueError(msg)

        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            kind = _kind(_hints()[f.name])
            error = _type_error(f.name, kind, value)
            need(error is None, error or "")
            if kind == "float":
                need(math.isfinite(value), f"{f.name} must be a finite number, got {value}")
            elif kind == "int" and f.name not in ("seed", "threads"):
                need(value <= MAX_COUNT, f"{f.name} must be at most {MAX_COUNT:.0e}, got {value}")
        need(isinstance(self.task, str) and bool(self.task), f"task must be a non-empty task name, got {self.task!r}")
        need(0 <= self.seed <= MAX_SEED, f"seed must lie in [0, 2**32 - 1], got {self.seed}")
        need(self.total_steps >= 1, f"total_steps must be >= 1, got {self.total_steps}")
        need(self.init_random_steps >= 0, f"init_random_steps must be >= 0, got {self.init_random_steps}")
        need(self.frames_per_batch >= 1, f"frames_per_batch must be >= 1, got {self.frames_per_batch}")
        need(
            self.init_random_steps < self.total_steps,
            f"init_random_steps ({self.init_random_steps}) must be below total_steps ({self.total_steps}): "
            "the policy would never act; lower init_random_steps or raise total_steps",
        )
        need(1 <= self.num_envs <= MAX_THREADS, f"num_envs must lie in [1, {MAX_THREADS}], got {self.num_envs}")
        need(
            self.frames_per_batch % self.num_envs == 0,
            f"frames_per_batch ({self.frames_per_batch}) must be a multiple of num_envs ({self.num_envs}): "
            "each batch holds the same number of steps of every env",
        )
        need(
            self.batched_env in ("serial", "parallel"),
            f"batched_env must be 'serial' or 'parallel', got {self.batched_env!r}",
        )
        need(
            0 < self.updates_per_step <= MAX_UPDATES_PER_STEP,
            f"updates_per_step must lie in (0, {MAX_UPDATES_PER_STEP}], got {self.updates_per_step:g}: "
            "it is the number of gradient updates per env step (the paper uses 1)",
        )
        need(
            round(self.frames_per_batch * self.updates_per_step) >= 1,
            f"frames_per_batch * updates_per_step = {self.frames_per_batch * self.updates_per_step:g} "
            "rounds to 0 updates per batch; raise frames_per_batch or updates_per_step",
        )
        need(
            len(self.hidden_sizes) >= 1 and all(int(h) >= 1 for h in self.hidden_sizes),
            f"hidden_sizes must be one or more positive widths, got {tuple(self.hidden_sizes)}",
        )
        need(self.num_critics >= 1, f"num_critics must be >= 1, got {self.num_critics}")
        need(self.lr_actor > 0, f"lr_actor must be > 0, got {self.lr_actor}")
        need(self.lr_critic > 0, f"lr_critic must be > 0, got {self.lr_critic}")
        need(self.batch_size >= 1, f"batch_size must be >= 1, got {self.batch_size}")
        need(
            self.buffer_size >= self.batch_size,
            f"buffer_size must be >= batch_size ({self.batch_size}), got {self.buffer_size}",
        )
        need(0.0 <= self.gamma <= 1.0, f"gamma must lie in [0, 1], got {self.gamma}")
        need(0.0 < self.tau <= 1.0, f"tau must lie in (0, 1], got {self.tau}")
        need(self.policy_delay >= 1, f"policy_delay must be >= 1, got {self.policy_delay}")
        need(self.policy_noise >= 0, f"policy_noise must be >= 0, got {self.policy_noise}")
        need(self.noise_clip >= 0, f"noise_clip must be >= 0, got {self.noise_clip}")
        need(self.exploration_noise >= 0, f"exploration_noise must be >= 0, got {self.exploration_noise}")
        need(
            self.buffer_storage in ("memory", "memmap"),
            f"buffer_storage must be 'memory' or 'memmap', got {self.buffer_storage!r}",
        )
        need(self.priority_alpha >= 0, f"priority_alpha must be >= 0, got {self.priority_alpha}")
        need(self.priority_beta >= 0, f"priority_beta must be >= 0, got {self.priority_beta}")
        need(self.eval_every >= 0, f"eval_every must be >= 0, got {self.eval_every}")
        need(self.eval_episodes >= 1, f"eval_episodes must be >= 1, got {self.eval_episodes}")
        need(
            self.logger in ("csv", "tensorboard", "wandb"),
            f"logger must be csv, tensorboard or wandb, got {self.logger!r}",
        )
        for name in ("logger_project", "logger_name"):
            problem = _name_problem(getattr(self, name))
            need(problem is None, f"{name} {problem}")
        need(self.checkpoint_every >= 0, f"checkpoint_every must be >= 0, got {self.checkpoint_every}")
        need(self.collector in ("lean", "torchrl"), f"collector must be 'lean' or 'torchrl', got {self.collector!r}")
        need(
            self.matmul_dtype in ("float32", "bfloat16"),
            f"matmul_dtype must be 'float32' or 'bfloat16', got {self.matmul_dtype!r}",
        )
        need(0 <= self.threads <= MAX_THREADS, f"threads must lie in [0, {MAX_THREADS}], got {self.threads}")
        device_error = device_problem(self.device)
        need(device_error is None, device_error or "")
        self._check_memory()

    def _check_memory(self) -> None:
        """Refuse sizes that cannot fit at the least they would take (:func:`~td3_rl.trainers.resources.check_memory`)."""
        check_memory(self)

    @classmethod
    def for_task(cls, task: str, **changes: Any) -> TD3Config:
        """The recipe settings of ``task``: the paper's defaults with the task's random start steps.

        The task table (:data:`td3_rl.envs.TASKS`) is the one place a task's own settings
        live; the recipes, ``td3-rl train --task`` and sweeps all start from here. A table
        task's gymnasium id gets that task's settings (``HalfCheetah-v5`` those of
        ``mujoco_halfcheetah``); any other gymnasium id gets 1e3 random steps, the paper's
        value for every task but HalfCheetah and Ant.

        Example:
            >>> TD3Config.for_task("halfcheetah").init_random_steps, TD3Config.for_task("walker2d").init_random_steps
            (10000, 1000)
            >>> TD3Config.for_task("mujoco_ant").init_random_steps, TD3Config.for_task("HalfCheetah-v5").init_random_steps
            (10000, 10000)
            >>> TD3Config.for_task("Pendulum-v1", seed=3).init_random_steps
            1000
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
        d = dataclasses.asdict(self)
        d["hidden_sizes"] = list(self.hidden_sizes)
        return d

    @classmethod
    def fill_defaults(cls, data: dict[str, Any]) -> dict[str, Any]:
        """``data`` with every field it lacks set to its default (JSON form, as :meth:`to_dict`).

        A run or sweep written before a field existed ran with that field's default,
        so this is how old ``config.json`` / ``sweep.json`` files are compared and grouped.

        Example:
            >>> TD3Config.fill_defaults({"tau": 0.01})["matmul_dtype"]
            'float32'
        """
        return {**cls().to_dict(), **data}

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, source: str | Path | None = None) -> TD3Config:
        """Build a config from :meth:`to_dict` output (a parsed config file), strictly.

        Every value must have its field's type (an integral float such as ``1e6``
        counts as an integer); unknown keys are refused; missing ones take their
        defaults. Ranges are :meth:`validate`'s job.

        Args:
            data: field name -> JSON value.
            source: the file it came from, named in every error.

        Raises:
            ConfigFileError: not a dict, an unknown key, or a value of the wrong type.
        """
        where = f"{source}: " if source is not None else ""
        if not isinstance(data, dict):
            raise ConfigFileError(f"{where}a config must be a JSON object of fields, got a {type(data).__name__}")
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(data) - set(names), key=str)
        if unknown:
            raise ConfigFileError(f"{where}unknown config fields: {', '.join(map(str, unknown))}")
        values = {}
        for name in names:
            if name in data:
                try:
                    values[name] = _from_json(name, _kind(_hints()[name]), data[name])
                except ValueError as err:
                    raise ConfigFileError(f"{where}{err}") from None
        return cls(**values)

    def save(self, path: str | Path) -> None:
        """Write the config as JSON, atomically (a reader never sees half a file)."""
        from td3_rl.run_folder.atomic import write_text_atomic

        write_text_atomic(Path(path), json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> TD3Config:
        """Read a config written by :meth:`save` (or by hand), strictly (see :meth:`from_dict`).

        Raises:
            FileNotFoundError: no such file.
            ConfigFileError: a folder, unreadable, not JSON, or not a valid config; the
                message names the file.
        """
        path = Path(path)
        if path.is_dir():
            raise ConfigFileError(f"{path} is a folder, not a config file")
        try:
            text = path.read_text()
        except FileNotFoundError:
            raise FileNotFoundError(f"config file {path} does not exist") from None
        except (OSError, UnicodeDecodeError) as err:
            raise ConfigFileError(f"cannot read config file {path}: {err}") from None
        try:
            data = json.loads(text)
        except ValueError as err:
            raise ConfigFileError(f"{path} is not valid JSON: {err}") from None
        return cls.from_dict(data, source=path)

    def replace(self, **changes: Any) -> TD3Config:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)


def _attributes_section(cls: type) -> str:
    """A Google-style ``Attributes:`` section of ``cls``'s fields: name, default and help text.

    Example:
        >>> print(_attributes_section(TD3Config).splitlines()[1])
            task: Task name from td3_rl.envs.tasks.TASKS (e.g. hopper) or any registered
    """
    lines = ["Attributes:"]
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        text = f"{f.name}: {f.metadata['help']} Default: {default!r}."
        wrap = {"break_on_hyphens": False, "break_long_words": False}  # keep "half-range" and paths whole
        lines += textwrap.wrap(text, 88, initial_indent="    ", subsequent_indent="        ", **wrap)
    return "\n".join(lines)


# help(TD3Config) lists every field's meaning, from the texts --help prints.
TD3Config.__doc__ = f"{inspect.cleandoc(TD3Config.__doc__ or '')}\n\n{_attributes_section(TD3Config)}\n"
