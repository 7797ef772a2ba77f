"""Command-line options from :class:`~td3_rl.trainers.config.TD3Config`, shared by
``td3-rl`` subcommands, sweeps and recipes.

Example:
    >>> import argparse
    >>> from td3_rl.trainers.config import TD3Config
    >>> parser = argparse.ArgumentParser()
    >>> add_config_arguments(parser, TD3Config())
    >>> ns = parser.parse_args(["--total-steps", "2e5", "--hidden-sizes", "64", "64", "--no-progress"])
    >>> cfg = config_from_args(ns, TD3Config(task="hopper"))
    >>> cfg.task, cfg.total_steps, cfg.hidden_sizes, cfg.progress, cfg.seed
    ('hopper', 200000, (64, 64), False, 0)
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import typing
from collections.abc import Iterator
from typing import Any

from td3_rl.errors import TD3RLError
from td3_rl.trainers.config import TD3Config

__all__ = [
    "CommandError",
    "user_errors",
    "parse_int",
    "parse_override",
    "add_config_arguments",
    "config_from_args",
    "resolve_config",
    "check_config",
]


class CommandError(TD3RLError):
    """A user mistake: printed as ``td3-rl: error: <message>``, exit code 2."""


@contextlib.contextmanager
def user_errors(*types: type[BaseException]) -> Iterator[None]:
    """Turn the given exception types raised in the block into :class:`CommandError`."""
    try:
        yield
    except types as err:
        raise CommandError(str(err) or type(err).__name__) from err


def parse_int(text: str) -> int:
    """An int that may be written as ``200000``, ``200_000`` or ``2e5``."""
    try:
        return int(text)
    except ValueError:
        value = float(text)
        if not value.is_integer():
            raise
        return int(value)


parse_int.__name__ = "int"  # argparse names the type in "invalid int value: ..."


def parse_override(text: str) -> tuple[str, Any]:
    """``--override`` text: ``KEY=VALUE`` (the field set to VALUE) or ``KEY`` (the value given
    by the field's own option), both naming a field a resume may change.

    VALUE is read as the field's type: ``2e5`` for an integer, ``true``/``false`` for a
    flag, widths separated by spaces or commas for ``hidden_sizes``.

    Example:
        >>> parse_override("lr-critic=3e-4"), parse_override("policy_delay=3"), parse_override("tau")
        (('lr_critic', 0.0003), ('policy_delay', 3), ('tau', Ellipsis))
        >>> parse_override("batch_size=1.5")
        Traceback (most recent call last):
        ...
        ValueError: --override batch_size=1.5: batch_size must be an integer, got '1.5'

    Returns:
        ``(field, value)``; the value is ``...`` when only the key was given.

    Raises:
        ValueError: no such field, or a value that is not of its type.
    """
    key, sep, raw = text.partition("=")
    name = key.strip().replace("-", "_")
    hints = typing.get_type_hints(TD3Config)
    if name not in hints:
        raise ValueError(f"--override {text}: {name!r} is not a config field")
    if not sep:
        return name, ...
    hint, raw = hints[name], raw.strip()
    try:
        if hint is bool:
            if raw.lower() not in ("true", "false"):
                raise ValueError
            return name, raw.lower() == "true"
        if hint is int:
            return name, parse_int(raw)
        if hint is float:
            return name, float(raw)
        if typing.get_origin(hint) is tuple:
            return name, tuple(parse_int(part) for part in raw.replace(",", " ").split())
        return name, raw
    except ValueError:
        want = {bool: "true or false", int: "an integer", float: "a number"}.get(hint, "a list of integers")
        raise ValueError(f"--override {text}: {name} must be {want}, got {raw!r}") from None


def _show(value: Any) -> str:
    """How a default reads on the command line."""
    if isinstance(value, tuple):
        return " ".join(map(str, value))
    if isinstance(value, str):
        return repr(value) if not value else value
    return str(value)


def add_config_arguments(parser: argparse.ArgumentParser, defaults: TD3Config) -> None:
    """Add one ``--kebab-case`` option per :class:`TD3Config` field to ``parser``.

    Help text comes from the field's ``metadata["help"]`` followed by the default
    taken from ``defaults`` (a recipe passes its own config, so ``--help`` shows
    the recipe's values). Choices come from ``metadata["choices"]``; bools become
    ``--flag/--no-flag``; tuples take one or more ints. Options the user does not
    give are absent from the parsed namespace, so :func:`config_from_args` only
    changes what was given.
    """
    hints = typing.get_type_hints(TD3Config)
    group = parser.add_argument_group("TD3 config (defaults shown are this command's)")
    for f in dataclasses.fields(TD3Config):
        hint, default = hints[f.name], getattr(defaults, f.name)
        text = f.metadata.get("help", "").replace("%", "%%")  # argparse %-formats help
        kwargs: dict[str, Any] = {"dest": f.name, "default": argparse.SUPPRESS}
        if hint is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
            text += f" (default: {'on' if default else 'off'})"
        else:
            if typing.get_origin(hint) is tuple:
                (item, *_), kwargs["nargs"] = typing.get_args(hint), "+"
                kwargs["type"] = parse_int if item is int else item
            else:
                kwargs["type"] = parse_int if hint is int else hint
            kwargs["metavar"] = {int: "N", float: "X"}.get(hint, f.name.upper())
            if kwargs.get("nargs"):
                kwargs["metavar"] = "N"
            if "choices" in f.metadata:
                kwargs["choices"] = tuple(f.metadata["choices"])
                kwargs["metavar"] = "{" + ",".join(map(str, kwargs["choices"])) + "}"
            text += f" (default: {_show(default)})"
        group.add_argument("--" + f.name.replace("_", "-"), help=text, **kwargs)


def config_from_args(ns: argparse.Namespace, base: TD3Config) -> TD3Config:
    """``base`` with the config options present in ``ns`` applied (others ignored)."""
    hints = typing.get_type_hints(TD3Config)
    changes = {}
    for f in dataclasses.fields(TD3Config):
        if hasattr(ns, f.name):
            value = getattr(ns, f.name)
            changes[f.name] = tuple(value) if typing.get_origin(hints[f.name]) is tuple else value
    return base.replace(**changes)


def resolve_config(ns: argparse.Namespace, base: TD3Config) -> TD3Config:
    """:func:`config_from_args`, except that ``--resume`` of an existing run starts
    from the run's saved ``config.json``, so only what changes (``--total-steps``)
    needs giving again. Fields ``config.json`` lacks, or all of them where it was
    deleted, come from the checkpoint resumed from
    (:func:`~td3_rl.trainers.resume.run_config`).

    Raises:
        CommandError: the saved config cannot be read.
    """
    from td3_rl.run_folder.state import check_writable_folder

    config = config_from_args(ns, base)
    saved = config.resolved_run_dir / "config.json"
    if config.resume:
        with user_errors(ValueError):  # a name the file system cannot look up
            check_writable_folder(config.resolved_run_dir)
    if config.resume and saved.parent.is_dir():
        from td3_rl.trainers.resume import run_config

        with user_errors(ValueError, OSError):
            found = run_config(saved.parent, getattr(ns, "from_checkpoint", None))
        if found is not None:
            config = config_from_args(ns, found)
    return config


def check_config(config: TD3Config) -> None:
    """Validate a config, its run folder and its task before training starts.

    The cheap checks come first; the task's action space needs its env built
    (cheap too: pybullet connects only on reset), so it is checked last.

    Raises:
        CommandError: a value is out of range, the run folder cannot be written,
            the task is unknown, its action space is not continuous, or it needs a
            package that is not installed (MuJoCo).
    """
    from td3_rl.envs.tasks import make_env, resolve_env_id
    from td3_rl.run_folder.state import check_writable_folder

    with user_errors(ValueError, ImportError):
        config.validate()
        check_writable_folder(config.resolved_run_dir)
        resolve_env_id(config.task)
        make_env(config.task).close()
