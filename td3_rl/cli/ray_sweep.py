"""Sweeps and searches on Ray Tune, on this machine or a cluster.

``td3-rl sweep ... --backend ray [--address auto|HOST:PORT|ray://HOST:PORT]
[--cpus-per-run N] [--gpus-per-run F] [--max-failures N]`` runs every seed of a
sweep as a Ray Tune trial (:mod:`td3_rl.cli.ray_trial`): :class:`RayTune` is the
:class:`~td3_rl.cli.sweep.Scheduler` beside the local pool. A trial runs the command the local pool runs
(``python -m td3_rl.cli train``, from :meth:`Sweep.jobs
<td3_rl.cli.sweep.Sweep.jobs>`) in the sweep's run folder and reports each
evaluation to Tune as ``step``, ``eval_return`` and ``eval_return_std``. The
folders are those of the local backend, so ``td3-rl table`` and ``td3-rl plot``
read them unchanged; Tune's own records go to ``<sweep_dir>/tune/``::

    runs/sweeps/<task>[-<ablation>]/
        sweep.json, seed<k>/    as with the local pool (seed<k>/.trial.lock: see below)
        tune/<date-time>/       Tune's experiment state, one folder per invocation

Faults: a trial that fails (its worker died, its training exited early) is
retried up to ``--max-failures`` times and resumes from the run's newest
checkpoint (``train --resume``). Re-running the same command skips finished
runs, as with the local pool. Ctrl-C (or SIGTERM) stops the trials: each
training gets SIGINT, writes a checkpoint and exits, and the command waits for
it. A training holds ``seed<k>/.trial.lock`` (a ``flock``) while it runs, so a
retry never starts beside a training that is still writing its checkpoint.

On a cluster the sweep folder must be on a file system that every node mounts
at the same path (runs write there directly). Ray is an extra
(``pip install 'td3_rl[ray]'``); this module imports it only when a Ray sweep
starts, so the local pool needs none.

:func:`search_trainable` makes the same trial a Tune trainable for a
hyperparameter search (docs/ray.md: Optuna and ASHA): each trial is a one-seed
sweep folder under the search folder.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import signal
import socket
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from td3_rl.cli.ray_trial import SearchTrials, trial_class, wait_for_runs
from td3_rl.cli.run_dirs import checkpoint_step
from td3_rl.cli.sweep import Job, Sweep, SweepError

__all__ = ["RayTune", "connect", "import_ray", "run_sweeps", "search_trainable"]

TUNE_DIR = "tune"
INSTALL_HINT = "pip install 'td3_rl[ray]'"


def import_ray() -> Any:
    """``import ray`` (with Tune), or :class:`SweepError` saying how to install it."""
    try:
        import ray
        import ray.tune  # noqa: F401
    except ImportError as err:
        raise SweepError(f"--backend ray needs Ray Tune ({err}); install it with {INSTALL_HINT}") from None
    return ray


def connect(ray: Any, address: str | None) -> bool:
    """Connect to the Ray cluster at ``address`` (else ``$RAY_ADDRESS``), or start a local
    instance when neither is set. A Ray already initialized in this process (a test, a
    notebook) is used as it is.

    Returns:
        Whether this call started or joined Ray (and so should shut it down).

    Raises:
        SweepError: no cluster answers at the address, or Ray Client is missing.
    """
    if ray.is_initialized():
        return False
    address = address or os.environ.get("RAY_ADDRESS") or None
    where = f"the Ray cluster at {address}" if address else "a local Ray instance"
    why = _unreachable(address) if address else None
    if why:
        raise SweepError(f"cannot connect to {where}: {why}")
    # Through Ray Client, Tune (and so the progress lines) runs on the head node.
    client = bool(address) and address.startswith("ray://")
    kwargs: dict[str, Any] = {"log_to_driver": client, "logging_level": logging.WARNING}
    if client:  # without Tune's tables there too (see _quiet_tune)
        kwargs["runtime_env"] = {"env_vars": {"RAY_AIR_NEW_OUTPUT": "0"}}
    try:
        if address:
            ray.init(address=address, **kwargs)
        else:
            ray.init(address="local", include_dashboard=False, **kwargs)
    except (ConnectionError, ValueError, RuntimeError, TimeoutError, SystemExit) as err:
        first = (str(err).strip().splitlines() or [type(err).__name__])[0]
        raise SweepError(f"cannot connect to {where}: {first}") from None
    return True


def _unreachable(address: str, timeout_s: float = 10.0) -> str | None:
    """Why nothing listens at ``[ray://]HOST:PORT`` (``None``: something does, or ``auto``).

    Ray itself waits minutes for a cluster that is not there; a TCP connection
    tells at once.

    Example:
        >>> _unreachable("auto") is None, _unreachable("nohost")
        (True, 'not auto, HOST:PORT or ray://HOST:PORT')
    """
    if address in ("auto", "local"):
        return None
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not host or not port.isdigit():
        return "not auto, HOST:PORT or ray://HOST:PORT"
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as err:
        return str(err) or type(err).__name__
    return None


# --------------------------------------------------------------------------- the driver
def _progress_callback(total: Mapping[str, int], run_dirs: Mapping[str, Path], out: Callable[[str], None]) -> Any:
    from ray import tune

    class Progress(tune.Callback):
        def on_trial_result(self, iteration, trials, trial, result, **info):
            name = trial.config["run"]
            if result.get("stopped"):  # the training has exited
                step = checkpoint_step(run_dirs[name])
                out(f"{name}: stopped; {'no checkpoint yet' if step is None else f'checkpoint at step {step}'}")
            elif "eval_return" in result:
                out(f"{name}: {result['step']}/{total[name]} steps, eval {result['eval_return']:.1f}")

        def on_trial_recover(self, iteration, trials, trial, **info):
            out(f"{trial.config['run']}: failed ({_first_line(trial)}); retrying from its last checkpoint")

        def on_trial_error(self, iteration, trials, trial, **info):
            out(f"{trial.config['run']}: FAILED ({_first_line(trial)}), no retries left")

        def on_trial_complete(self, iteration, trials, trial, **info):
            if not (trial.last_result or {}).get("stopped"):
                out(f"{trial.config['run']}: done")

    return Progress()


def _first_line(trial: Any) -> str:
    with contextlib.suppress(OSError, TypeError, AttributeError):
        text = Path(trial.error_file).read_text() if trial.error_file else ""
        lines = [line for line in text.splitlines() if line.strip()]
        return lines[-1].strip()[:300] if lines else "no error recorded"
    return "no error recorded"


def _run_name(sweep: Sweep, seed: int, many: bool) -> str:
    return f"{sweep.sweep_dir.name}-seed{seed}" if many else f"seed {seed}"


def _plan(
    planned: Sequence[tuple[Sweep, Sequence[Job]]], threads: int, out: Callable[[str], None]
) -> tuple[dict[str, tuple[Sweep, int, int]], dict[str, int | None], dict[str, int], dict[str, Path]]:
    """Name each run, print its status; the runs to start, the codes of those finished before,
    each run's budget and folder."""
    many = len(planned) > 1
    runs: dict[str, tuple[Sweep, int, int]] = {}
    codes: dict[str, int | None] = {}
    total: dict[str, int] = {}
    run_dirs: dict[str, Path] = {}
    for sweep, jobs in planned:
        for seed, job in zip(sweep.seeds, jobs):
            name = _run_name(sweep, seed, many)
            out(f"{name}: {job.status}")
            total[name], run_dirs[name] = job.total_steps, sweep.run_dir(seed)
            if job.argv is None:
                codes[name] = None
            else:
                runs[name] = (sweep, seed, threads)
    return runs, codes, total, run_dirs


def _resolved(sweep: Sweep) -> Sweep:
    """The sweep with an absolute folder: Ray's workers run elsewhere than this process."""
    return dataclasses.replace(sweep, sweep_dir=Path(sweep.sweep_dir).resolve())


def run_sweeps(
    sweeps: Sequence[Sweep],
    *,
    cpus_per_run: float = 1.0,
    gpus_per_run: float = 0.0,
    max_failures: int = 3,
    max_concurrent: int | None = None,
    storage_path: str | Path | None = None,
    out: Callable[[str], None] = print,
) -> dict[str, int | None]:
    """Run the seeds of ``sweeps`` (e.g. tasks x ablations) as Ray Tune trials; Ray must be
    initialized (:func:`connect`), and each sweep recorded (:meth:`Sweep.record`).

    Args:
        sweeps: the sweeps; runs are named ``seed <k>``, or ``<sweep folder>-seed<k>`` for several.
        cpus_per_run: CPUs reserved per trial (also the training's torch threads).
        gpus_per_run: GPUs reserved per trial.
        max_failures: retries of a failed trial, each resuming from its last checkpoint.
        max_concurrent: trials at a time (default: as many as the resources allow).
        storage_path: Tune's records (default: ``<first sweep folder>/tune``).
        out: where progress lines go.

    Returns:
        Run name -> ``None`` (finished before, skipped), ``0`` (finished now) or ``1`` (failed).

    Raises:
        KeyboardInterrupt: Ctrl-C or SIGTERM; every training wrote a checkpoint and exited.
    """
    scheduler = RayTune(
        cpus_per_run=cpus_per_run,
        gpus_per_run=gpus_per_run,
        max_failures=max_failures,
        max_concurrent=max_concurrent,
        storage_path=storage_path,
        out=out,
    )
    return scheduler.run_all([(s, s.jobs(scheduler.threads)) for s in map(_resolved, sweeps)])


def _tuner(
    scheduler: RayTune,
    runs: Mapping[str, tuple[Sweep, int, int]],
    storage: Path,
    name: str,
    callback: Any,
) -> Any:
    """The Tune ``Tuner`` of one invocation: a grid over the run names."""
    from ray import tune

    trainable = tune.with_resources(
        tune.with_parameters(trial_class(), runs=runs, stop_file=storage / f"{name}.stop"),
        {"cpu": scheduler.cpus_per_run, "gpu": scheduler.gpus_per_run},
    )
    return tune.Tuner(
        trainable,
        param_space={"run": tune.grid_search(list(runs))},
        tune_config=tune.TuneConfig(
            max_concurrent_trials=scheduler.max_concurrent,
            reuse_actors=False,
            trial_name_creator=lambda trial: trial.config["run"].replace(" ", ""),
            trial_dirname_creator=lambda trial: trial.config["run"].replace(" ", ""),
        ),
        run_config=tune.RunConfig(
            name=name,
            storage_path=str(storage),
            failure_config=tune.FailureConfig(max_failures=scheduler.max_failures),
            checkpoint_config=tune.CheckpointConfig(checkpoint_at_end=False),
            callbacks=[callback],
            verbose=0,
        ),
    )


def _final_codes(
    grid: Any, runs: Mapping[str, Any], total: Mapping[str, int], run_dirs: Mapping[str, Path]
) -> tuple[dict[str, int], list[str]]:
    """``0`` for each run that reached its budget, ``1`` for each that failed; the ones stopped."""
    errors = {result.config["run"]: result.error for result in grid if result.config}
    codes: dict[str, int] = {}
    stopped = []
    for name in runs:
        if (checkpoint_step(run_dirs[name]) or 0) >= total[name]:
            codes[name] = 0
        elif errors.get(name) is not None:
            codes[name] = 1
        else:  # stopped by Ctrl-C
            stopped.append(name)
    return codes, stopped


class _DropTrialFailures(logging.Filter):
    """Tune logs each trial failure with a traceback; the progress lines already say it."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith(("Trial task failed", "Trials did not complete"))


@contextlib.contextmanager
def _quiet_tune() -> Iterator[None]:
    """Tune without its tables, info lines and failure tracebacks (error.txt files keep them)."""
    old_env = os.environ.get("RAY_AIR_NEW_OUTPUT")
    os.environ["RAY_AIR_NEW_OUTPUT"] = "0"  # verbose=0 silences the older reporter only
    drop = _DropTrialFailures()
    loggers = [logging.getLogger(name) for name in ("ray.tune.tune", "ray.tune.execution.tune_controller")]
    levels = [log.level for log in loggers]
    for log in loggers:
        log.addFilter(drop)
        log.setLevel(max(log.getEffectiveLevel(), logging.WARNING))
    try:
        yield
    finally:
        for log, level in zip(loggers, levels):
            log.removeFilter(drop)
            log.setLevel(level)
        _restore_env("RAY_AIR_NEW_OUTPUT", old_env)


def _restore_env(name: str, value: str | None) -> None:
    if value is None:
        os.environ.pop(name, None)
    else:
        os.environ[name] = value


@contextlib.contextmanager
def _stop_on_signals(stop_file: Path, out: Callable[[str], None]) -> Iterator[None]:
    """Ctrl-C or SIGTERM creates ``stop_file``: every trial sees it, stops its training with
    SIGINT (a checkpoint), waits for it and ends; a second one leaves at once.

    Tune's own SIGINT handler would end the trials' processes after a few seconds,
    which may cut a checkpoint short, so it is off meanwhile.
    """

    def handler(signum: int, frame: Any) -> None:
        if stop_file.exists():
            raise KeyboardInterrupt("interrupted again; runs still writing a checkpoint may not have finished it")
        stop_file.touch()
        out("interrupted: every run writes a checkpoint and stops (Ctrl-C again to leave at once)")

    old_env = os.environ.get("TUNE_DISABLE_SIGINT_HANDLER")
    os.environ["TUNE_DISABLE_SIGINT_HANDLER"] = "1"
    old: dict[int, Any] = {}
    try:
        for signum in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(ValueError):  # only the main thread may set handlers
                old[signum] = signal.signal(signum, handler)
        if old and hasattr(signal, "SIGUSR1"):  # Tune sets its own and leaves it behind
            old[signal.SIGUSR1] = signal.getsignal(signal.SIGUSR1)
        yield
    finally:
        for signum, previous in old.items():
            signal.signal(signum, previous)
        _restore_env("TUNE_DISABLE_SIGINT_HANDLER", old_env)


# --------------------------------------------------------------------------- the scheduler
@dataclasses.dataclass
class RayTune:
    """The Ray scheduler of ``td3-rl sweep --backend ray``: one Tune trial per run.

    Attributes:
        address: the Ray cluster (:func:`connect`); ``None``: ``$RAY_ADDRESS``, else a local Ray.
        cpus_per_run: CPUs reserved per trial (also the training's torch threads).
        gpus_per_run: GPUs reserved per trial.
        max_failures: retries of a failed trial, each resuming from its last checkpoint.
        max_concurrent: trials at a time (default: as many as the resources allow).
        storage_path: Tune's records (default: ``<first sweep folder>/tune``).
        out: where progress lines go.
    """

    address: str | None = None
    cpus_per_run: float = 1.0
    gpus_per_run: float = 0.0
    max_failures: int = 3
    max_concurrent: int | None = None
    storage_path: str | Path | None = None
    out: Callable[[str], None] = print
    available: dict[str, float] = dataclasses.field(default_factory=dict)

    @classmethod
    def for_sweep(cls, sweep: Sweep, **options: Any) -> RayTune:
        """A scheduler for ``sweep`` with checked options (``None`` values take the defaults).

        Raises:
            SweepError: an option is out of range or does not fit the sweep's device.
        """
        scheduler = cls(**{k: v for k, v in options.items() if v is not None})
        if scheduler.max_failures < 0:
            raise SweepError(f"--max-failures must be >= 0, got {scheduler.max_failures}")
        if scheduler.max_concurrent is not None and scheduler.max_concurrent < 1:
            raise SweepError(f"--workers must be >= 1, got {scheduler.max_concurrent}")
        gpus, device = scheduler.gpus_per_run, sweep.template.device
        if gpus < 0:
            raise SweepError(f"--gpus-per-run must be >= 0, got {gpus}")
        if gpus > 0 and device == "cpu":
            raise SweepError("--gpus-per-run reserves GPUs, but the runs train on the CPU: add --device cuda")
        if gpus == 0 and device.startswith("cuda"):
            raise SweepError(f"--device {device} needs --gpus-per-run (Ray hides GPUs from runs that reserve none)")
        return scheduler

    @property
    def threads(self) -> int:
        """Torch threads of each run: its CPUs."""
        return max(1, int(self.cpus_per_run))

    @contextlib.contextmanager
    def session(self) -> Iterator[None]:
        """Connected to Ray while the sweep runs (a Ray this call started is shut down after).

        Raises:
            SweepError: Ray is missing, the address does not answer, or a run needs more
                than this machine has (nothing was written).
        """
        ray = import_ray()
        sigterm = signal.getsignal(signal.SIGTERM)  # ray.init sets its own and leaves it behind
        started = connect(ray, self.address)
        try:
            self.available = dict(ray.cluster_resources())
            cpus, gpus = self.available.get("CPU", 0), self.available.get("GPU", 0)
            if started and (self.cpus_per_run > cpus or self.gpus_per_run > gpus):
                raise SweepError(
                    f"a run needs {self.cpus_per_run:g} CPU(s) and {self.gpus_per_run:g} GPU(s), "
                    f"but this machine has {cpus:g} and {gpus:g}"
                )
            yield
        finally:
            if started:
                ray.shutdown()
                with contextlib.suppress(ValueError, TypeError):  # not the main thread
                    signal.signal(signal.SIGTERM, sigterm)

    def describe(self, jobs: Sequence[Job]) -> str:
        """The cluster's resources and each run's share, for the sweep's header."""
        cpus, gpus = self.available.get("CPU", 0), self.available.get("GPU", 0)
        return (
            f"on Ray ({cpus:g} CPUs, {gpus:g} GPUs), "
            f"{self.cpus_per_run:g} CPU(s) and {self.gpus_per_run:g} GPU(s) per run"
        )

    def run(self, sweep: Sweep, jobs: Sequence[Job]) -> dict[str, int | None]:
        """Run one sweep's jobs as Tune trials (see :meth:`run_all`)."""
        return self.run_all([(_resolved(sweep), jobs)])

    def run_all(self, planned: Sequence[tuple[Sweep, Sequence[Job]]]) -> dict[str, int | None]:
        """Run the jobs of several sweeps (absolute folders) in one Tune experiment."""
        runs, codes, total, run_dirs = _plan(planned, self.threads, self.out)
        if not runs:
            return codes
        storage = Path(self.storage_path or planned[0][0].sweep_dir / TUNE_DIR).resolve()
        name = time.strftime("%Y%m%d-%H%M%S")
        stop_file = storage / f"{name}.stop"
        tuner = _tuner(self, runs, storage, name, _progress_callback(total, run_dirs, self.out))
        storage.mkdir(parents=True, exist_ok=True)
        self.out(f"Tune's records: {storage / name}")
        try:
            with _stop_on_signals(stop_file, self.out), _quiet_tune():
                grid = tuner.fit()
            interrupted = stop_file.exists()
        finally:
            stop_file.unlink(missing_ok=True)
        done, stopped = _final_codes(grid, runs, total, run_dirs)
        if interrupted and stopped:
            self.out(f"interrupted: waiting for {len(stopped)} run(s) to write a checkpoint")
            held = wait_for_runs([run_dirs[name] for name in stopped])
            if held:
                self.out(f"still training after the wait: {', '.join(map(str, held))}")
            raise KeyboardInterrupt("interrupted; run the same command again to resume")
        return {**codes, **done}


# --------------------------------------------------------------------------- searches
def search_trainable(
    task: str,
    root: str | Path,
    *,
    seed: int = 0,
    cpus_per_run: float = 1.0,
    gpus_per_run: float = 0.0,
    **fixed: Any,
) -> Any:
    """A Tune trainable for searches: a trial's config holds :class:`TD3Config
    <td3_rl.trainers.config.TD3Config>` fields (the sampled ones), ``fixed`` the rest.

    Each trial trains ``task`` with seed ``seed`` (or the config's ``seed``, if it samples
    one) into ``<root>/trial_<id>/seed<seed>``
    (a one-seed sweep folder; ``td3-rl table <root>`` lists them all) and reports
    ``step``, ``eval_return`` and ``eval_return_std`` at each evaluation. A trial
    that Tune stops (ASHA) gets SIGINT and writes a checkpoint.
    """
    import_ray()
    from ray import tune

    search = SearchTrials(task, Path(root).resolve(), seed, max(1, int(cpus_per_run)), dict(fixed))
    Sweep(task, [seed], overrides=search.fixed)  # the fixed settings are valid
    return tune.with_resources(
        tune.with_parameters(trial_class(), search=search), {"cpu": cpus_per_run, "gpu": gpus_per_run}
    )
