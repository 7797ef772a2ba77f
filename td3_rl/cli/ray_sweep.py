"""Sweeps and searches on Ray Tune, on this machine or a cluster (docs/ray.md).

:class:`RayTune` is the :class:`~td3_rl.cli.sweep.Scheduler` of ``td3-rl sweep --backend ray``:
every job of the sweep becomes a Tune trial (:mod:`td3_rl.cli.ray_trial`) that runs the
command the local pool would, in the same run folder, and reports each evaluation to Tune
(``step``, ``eval_return``, ``eval_return_std``); Tune's own records go to ``<sweep_dir>/tune/``.
A failed trial is retried from the run's newest checkpoint. Ray is imported only when a Ray
sweep starts.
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
from td3_rl.cli.run_dirs import signal_handlers
from td3_rl.cli.sweep import Job, Sweep, SweepError, announce
from td3_rl.errors import first_line

__all__ = ["RayTune", "connect", "import_ray", "run_sweeps", "search_trainable"]


def import_ray() -> Any:
    """``import ray`` (with Tune), or :class:`SweepError` saying how to install it."""
    try:
        import ray
        import ray.tune  # noqa: F401
    except ImportError as err:
        raise SweepError(f"--backend ray needs Ray Tune ({err}); install it with pip install 'td3_rl[ray]'") from None
    return ray


def connect(ray: Any, address: str | None) -> bool:
    """Connect to the Ray cluster at ``address`` (else ``$RAY_ADDRESS``), or start a local
    instance; a Ray already initialized in this process is used as it is. Returns whether
    this call started or joined Ray (and so should shut it down); :class:`SweepError` when
    no cluster answers at the address."""
    if ray.is_initialized():
        return False
    address = address or os.environ.get("RAY_ADDRESS") or None
    where = f"the Ray cluster at {address}" if address else "a local Ray instance"
    why = _unreachable(address) if address else None
    if why:
        raise SweepError(f"cannot connect to {where}: {why}")
    # Through Ray Client, Tune (and so the progress lines) runs on the head node: without its tables there too.
    client = bool(address) and address.startswith("ray://")
    kwargs: dict[str, Any] = {"log_to_driver": client, "logging_level": logging.WARNING}
    if client:
        kwargs["runtime_env"] = {"env_vars": {"RAY_AIR_NEW_OUTPUT": "0"}}
    try:
        if address:
            ray.init(address=address, **kwargs)
        else:
            ray.init(address="local", include_dashboard=False, **kwargs)
    except (ConnectionError, ValueError, RuntimeError, TimeoutError, SystemExit) as err:
        raise SweepError(f"cannot connect to {where}: {first_line(err)}") from None
    return True


def _unreachable(address: str, timeout_s: float = 10.0) -> str | None:
    """Why nothing listens at ``[ray://]HOST:PORT`` (``None``: something does, or ``auto``):
    Ray itself waits minutes for a cluster that is not there.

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
def _progress_callback(jobs: Mapping[str, Job], out: Callable[[str], None]) -> Any:
    from ray import tune

    class Progress(tune.Callback):
        def on_trial_result(self, iteration, trials, trial, result, **info):
            job = jobs[trial.config["run"]]
            if result.get("stopped"):  # the training has exited
                out(job.stopped_line())
            elif "eval_return" in result:
                out(f"{job.name}: {result['step']}/{job.total_steps} steps, eval {result['eval_return']:.1f}")

        def on_trial_recover(self, iteration, trials, trial, **info):
            out(f"{trial.config['run']}: failed ({_first_line(trial)}); retrying from its last checkpoint")

        def on_trial_error(self, iteration, trials, trial, **info):
            out(f"{trial.config['run']}: FAILED ({_first_line(trial)}), no retries left")

        def on_trial_complete(self, iteration, trials, trial, **info):
            if not (trial.last_result or {}).get("stopped"):
                out(f"{trial.config['run']}: done")

    return Progress()


def _first_line(trial: Any) -> str:
    """The last line of a failed trial's error file."""
    with contextlib.suppress(OSError, TypeError, AttributeError):
        lines = [line for line in Path(trial.error_file).read_text().splitlines() if line.strip()]
        return lines[-1].strip()[:300] if lines else "no error recorded"
    return "no error recorded"


def _resolved(sweep: Sweep) -> Sweep:
    """The sweep with an absolute folder: Ray's workers run elsewhere than this process."""
    return dataclasses.replace(sweep, sweep_dir=Path(sweep.sweep_dir).resolve())


def run_sweeps(sweeps: Sequence[Sweep], out: Callable[[str], None] = print, **options: Any) -> dict[str, int | None]:
    """Run the seeds of ``sweeps`` (e.g. tasks x ablations) in one Tune experiment; Ray must be
    initialized (:func:`connect`) and each sweep recorded (:meth:`Sweep.record`).

    ``options`` are :class:`RayTune`'s (``cpus_per_run``, ``max_failures``, ...). Returns run name
    (``<sweep folder>-seed<k>``, ``seed <k>`` for one sweep) -> ``None`` (finished before), ``0``
    (finished now) or ``1`` (failed).
    """
    scheduler = RayTune(out=out, **options)
    return scheduler.run_all([(s, s.jobs(scheduler.threads)) for s in map(_resolved, sweeps)])


@contextlib.contextmanager
def _env(name: str, value: str) -> Iterator[None]:
    """``$name`` set to ``value`` for the block."""
    old = os.environ.get(name)
    os.environ[name] = value
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = old


def _not_a_trial_failure(record: logging.LogRecord) -> bool:
    """Tune logs each trial failure with a traceback; the progress lines already say it."""
    return not str(record.msg).startswith(("Trial task failed", "Trials did not complete"))


@contextlib.contextmanager
def _quiet_tune() -> Iterator[None]:
    """Tune without its tables, info lines and failure tracebacks (error.txt files keep them)."""
    loggers = [logging.getLogger(name) for name in ("ray.tune.tune", "ray.tune.execution.tune_controller")]
    levels = [log.level for log in loggers]
    for log in loggers:
        log.addFilter(_not_a_trial_failure)
        log.setLevel(max(log.getEffectiveLevel(), logging.WARNING))
    try:
        with _env("RAY_AIR_NEW_OUTPUT", "0"):  # verbose=0 silences the older reporter only
            yield
    finally:
        for log, level in zip(loggers, levels):
            log.removeFilter(_not_a_trial_failure)
            log.setLevel(level)


@contextlib.contextmanager
def _stop_on_signals(stop_file: Path, out: Callable[[str], None]) -> Iterator[None]:
    """Ctrl-C or SIGTERM creates ``stop_file``: every trial sees it, stops its training with
    SIGINT (a checkpoint), waits for it and ends; a second one leaves at once.

    Tune's own SIGINT handler would end the trials' processes after a few seconds, which
    may cut a checkpoint short, so it is off meanwhile.
    """

    def handler(signum: int, frame: Any) -> None:
        if stop_file.exists():
            raise KeyboardInterrupt("interrupted again; runs still writing a checkpoint may not have finished it")
        stop_file.touch()
        out("interrupted: every run writes a checkpoint and stops (Ctrl-C again to leave at once)")

    # Tune sets its own SIGUSR1 handler and leaves it behind.
    with signal_handlers({signal.SIGINT: handler, signal.SIGTERM: handler, signal.SIGUSR1: None}):
        with _env("TUNE_DISABLE_SIGINT_HANDLER", "1"):
            yield


# --------------------------------------------------------------------------- the scheduler
@dataclasses.dataclass
class RayTune:
    """The Ray scheduler of ``td3-rl sweep --backend ray``: one Tune trial per run."""

    address: str | None = None  # the Ray cluster (connect); None: $RAY_ADDRESS, else a local Ray
    cpus_per_run: float = 1.0  # reserved per trial; also the training's torch threads
    gpus_per_run: float = 0.0
    max_failures: int = 3  # retries of a failed trial, each resuming from its last checkpoint
    max_concurrent: int | None = None  # trials at a time (default: as many as the resources allow)
    storage_path: str | Path | None = None  # Tune's records (default: <first sweep folder>/tune)
    out: Callable[[str], None] = print  # where progress lines go
    available: dict[str, float] = dataclasses.field(default_factory=dict)  # the cluster's, once connected

    @classmethod
    def for_sweep(cls, sweep: Sweep, **options: Any) -> RayTune:
        """A scheduler for ``sweep`` with checked options (``None`` values take the defaults);
        :class:`SweepError` for an option out of range or one that does not fit the sweep's device."""
        scheduler = cls(**{k: v for k, v in options.items() if v is not None})
        gpus, device = scheduler.gpus_per_run, sweep.template.device
        if scheduler.max_failures < 0:
            raise SweepError(f"--max-failures must be >= 0, got {scheduler.max_failures}")
        if scheduler.max_concurrent is not None and scheduler.max_concurrent < 1:
            raise SweepError(f"--workers must be >= 1, got {scheduler.max_concurrent}")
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
        """Connected to Ray while the sweep runs (a Ray this call started is shut down after);
        :class:`SweepError` when Ray is missing, the address does not answer, or a run needs
        more than this machine has."""
        ray = import_ray()
        with signal_handlers({signal.SIGTERM: None}):  # ray.init sets its own and leaves it behind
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

    def describe(self, jobs: Sequence[Job]) -> str:
        cpus, gpus = self.available.get("CPU", 0), self.available.get("GPU", 0)
        per_run = f"{self.cpus_per_run:g} CPU(s) and {self.gpus_per_run:g} GPU(s) per run"
        return f"on Ray ({cpus:g} CPUs, {gpus:g} GPUs), {per_run}"

    def run(self, sweep: Sweep, jobs: Sequence[Job]) -> dict[str, int | None]:
        return self.run_all([(_resolved(sweep), jobs)])

    def _tuner(self, runs: Mapping[str, tuple[Sweep, int, int]], storage: Path, name: str, callback: Any) -> Any:
        """The Tune ``Tuner`` of one invocation: a grid over the run names."""
        from ray import tune

        trainable = tune.with_resources(
            tune.with_parameters(trial_class(), runs=runs, stop_file=storage / f"{name}.stop"),
            {"cpu": self.cpus_per_run, "gpu": self.gpus_per_run},
        )
        return tune.Tuner(
            trainable,
            param_space={"run": tune.grid_search(list(runs))},
            tune_config=tune.TuneConfig(
                max_concurrent_trials=self.max_concurrent,
                reuse_actors=False,
                trial_name_creator=lambda trial: trial.config["run"].replace(" ", ""),
                trial_dirname_creator=lambda trial: trial.config["run"].replace(" ", ""),
            ),
            run_config=tune.RunConfig(
                name=name,
                storage_path=str(storage),
                failure_config=tune.FailureConfig(max_failures=self.max_failures),
                checkpoint_config=tune.CheckpointConfig(checkpoint_at_end=False),
                callbacks=[callback],
                verbose=0,
            ),
        )

    def run_all(self, planned: Sequence[tuple[Sweep, Sequence[Job]]]) -> dict[str, int | None]:
        """Run the jobs of several sweeps (absolute folders) in one Tune experiment; the runs
        are named ``<sweep folder>-seed<k>`` when there are several sweeps."""
        jobs: dict[str, Job] = {}
        runs: dict[str, tuple[Sweep, int, int]] = {}
        for sweep, sweep_jobs in planned:
            for seed, job in zip(sweep.seeds, sweep_jobs):
                if len(planned) > 1:
                    job = dataclasses.replace(job, name=f"{sweep.sweep_dir.name}-seed{seed}")
                jobs[job.name], runs[job.name] = job, (sweep, seed, self.threads)
        codes, pending = announce(list(jobs.values()), self.out)
        runs = {job.name: runs[job.name] for job in pending}
        if not runs:
            return codes
        storage = Path(self.storage_path or planned[0][0].sweep_dir / "tune").resolve()
        name = time.strftime("%Y%m%d-%H%M%S")
        stop_file = storage / f"{name}.stop"
        tuner = self._tuner(runs, storage, name, _progress_callback(jobs, self.out))
        storage.mkdir(parents=True, exist_ok=True)
        self.out(f"Tune's records: {storage / name}")
        try:
            with _stop_on_signals(stop_file, self.out), _quiet_tune():
                grid = tuner.fit()
            interrupted = stop_file.exists()
        finally:
            stop_file.unlink(missing_ok=True)
        errors = {result.config["run"]: result.error for result in grid if result.config}
        stopped = [n for n in runs if not jobs[n].finished() and errors.get(n) is None]  # by Ctrl-C
        if interrupted and stopped:
            self.out(f"interrupted: waiting for {len(stopped)} run(s) to write a checkpoint")
            held = wait_for_runs([jobs[n].run_dir for n in stopped])
            if held:
                self.out(f"still training after the wait: {', '.join(map(str, held))}")
            raise KeyboardInterrupt("interrupted; run the same command again to resume")
        return codes | {n: 0 if jobs[n].finished() else 1 for n in runs if n not in stopped}


# --------------------------------------------------------------------------- searches
def search_trainable(
    task: str, root: str | Path, *, seed: int = 0, cpus_per_run: float = 1.0, gpus_per_run: float = 0.0, **fixed: Any
) -> Any:
    """A Tune trainable for searches (docs/ray.md): a trial's config holds the sampled
    :class:`~td3_rl.trainers.config.TD3Config` fields, ``fixed`` the rest.

    Each trial trains ``task`` (seed ``seed``, or a sampled ``seed``) into the one-seed sweep
    folder ``<root>/trial_<id>`` and reports every evaluation; a trial that Tune stops (ASHA)
    gets SIGINT and writes a checkpoint.
    """
    import_ray()
    from ray import tune

    search = SearchTrials(task, Path(root).resolve(), seed, max(1, int(cpus_per_run)), dict(fixed))
    Sweep(task, [seed], overrides=search.fixed)  # the fixed settings are valid
    return tune.with_resources(
        tune.with_parameters(trial_class(), search=search), {"cpu": cpus_per_run, "gpu": gpus_per_run}
    )
