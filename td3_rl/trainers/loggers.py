"""The run's logger: TorchRL's CSV, TensorBoard or W&B logger, named by task and seed.

:func:`check_logger` runs before anything is written (the package, W&B's API key);
:func:`make_logger` builds the logger:

* ``csv``: ``<run_dir>/logs/scalars/<name>.csv``;
* ``tensorboard``: event files in ``<run_dir>/logs/<run name>/``, so ``tensorboard
  --logdir runs`` shows ``hopper/seed0/logs/hopper-seed0``;
* ``wandb``: W&B project ``logger_project`` (default ``td3_rl``), run name
  ``logger_name``, files under ``<run_dir>/wandb``.

The run name is ``logger_name`` or, by default, ``<task>-seed<seed>`` (:func:`run_name`).

Example:
    >>> from td3_rl.trainers.config import TD3Config
    >>> run_name(TD3Config(task="hopper", seed=3)), run_name(TD3Config(logger_name="lr3e-4"))
    ('hopper-seed3', 'lr3e-4')
    >>> run_name(TD3Config(task="my_pkg/Walker-v0"))
    'my_pkg_Walker-v0-seed0'
"""

from __future__ import annotations

import importlib.util
import netrc
import os
import sys
from pathlib import Path
from urllib.parse import urlparse

from torchrl.record.loggers import Logger

from td3_rl.errors import first_line
from td3_rl.trainers.config import TD3Config
from td3_rl.trainers.run import RunSetupError

__all__ = ["DEFAULT_PROJECT", "check_logger", "make_logger", "run_name"]

DEFAULT_PROJECT = "td3_rl"  # the W&B project of a run that names none


def run_name(cfg: TD3Config) -> str:
    """The name the logger gives the run: ``logger_name``, or ``<task>-seed<seed>``."""
    if cfg.logger_name:
        return cfg.logger_name
    return f"{cfg.task}-seed{cfg.seed}".replace("/", "_").replace("\\", "_")  # one folder name


def _installed(package: str) -> bool:
    return importlib.util.find_spec(package) is not None


def _wandb_key_problem() -> str | None:
    """Why W&B cannot log in here without asking (``None``: it can, or it will ask in a terminal)."""
    if os.environ.get("WANDB_MODE", "").lower() in ("offline", "disabled", "dryrun"):
        return None
    if os.environ.get("WANDB_API_KEY"):
        return None
    host = urlparse(os.environ.get("WANDB_BASE_URL") or "https://api.wandb.ai").hostname
    try:
        if netrc.netrc(os.environ.get("NETRC")).authenticators(host or ""):  # what `wandb login` writes
            return None
    except (OSError, netrc.NetrcParseError):
        pass
    if sys.stdin is not None and sys.stdin.isatty():
        return None  # W&B asks for the key in a terminal
    return (
        "logger='wandb' needs a W&B API key and none is set up (no WANDB_API_KEY, no `wandb login`, no terminal "
        "to ask in): run `wandb login`, set WANDB_API_KEY, or set WANDB_MODE=offline to log locally "
        "(or use logger='csv'); nothing was written"
    )


def check_logger(cfg: TD3Config) -> None:
    """Refuse a logger that could not start, before anything is written.

    Raises:
        ImportError: the logger's package is not installed.
        RunSetupError: W&B without an API key, where it cannot ask for one.
    """
    package = {"tensorboard": "tensorboard", "wandb": "wandb"}.get(cfg.logger)
    if package and not _installed(package):
        raise ImportError(
            f"logger={cfg.logger!r} needs the {package!r} package, which is not installed: "
            f"pip install 'td3_rl[{package}]' (or use logger='csv')"
        )
    if cfg.logger == "wandb" and (problem := _wandb_key_problem()) is not None:
        raise RunSetupError(problem)


def make_logger(cfg: TD3Config, run_dir: Path) -> Logger:
    """The logger of ``cfg.logger`` for the run in ``run_dir`` (see the module doc)."""
    from torchrl.record import loggers

    name = run_name(cfg)
    if cfg.logger == "csv":
        return loggers.CSVLogger(exp_name="logs", log_dir=str(run_dir))
    if cfg.logger == "tensorboard":
        return loggers.TensorboardLogger(exp_name=name, log_dir=str(run_dir / "logs"))
    project = cfg.logger_project or DEFAULT_PROJECT
    try:
        return loggers.WandbLogger(exp_name=name, save_dir=str(run_dir), project=project, config=cfg.to_dict())
    except Exception as err:  # W&B's errors (login, network, settings) share no base class
        raise RunSetupError(
            f"logger='wandb' could not start ({type(err).__name__}: {first_line(err)}): run `wandb login`, set "
            "WANDB_API_KEY, or set WANDB_MODE=offline to log locally (or use logger='csv')"
        ) from err
