"""Command-line options from :class:`~td3_rl.trainers.config.TD3Config`'s fields, shared by
``td3-rl`` subcommands, sweeps and recipes: each option's type, choices and help come
from its field, and pydantic reads each word as the field's type.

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
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Literal

from pydantic import TypeAdapter, ValidationError

from td3_rl.errors import TD3RLError
from td3_rl.trainers.config import TD3Config, read_config_file
from td3_rl.trainers.config_types import FROM_TEXT, Count, describe_error, text_type

__all__ = [
    "CommandError",
    "user_errors",
    "parse_int",
    "parse_override",
    "add_config_arguments",
    "config_from_args",
    "resolve_config",
    "check_config",
    "check_output_file",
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


def _field_types() -> dict[str, Any]:
    """Each field's type as a command-line word is read (no range: :meth:`TD3Config.validate` checks it)."""
    return {k: text_type(v) for k, v in typing.get_type_hints(TD3Config, include_extras=True).items()}


def _word_parser(hint: Any) -> Callable[[str], Any]:
    """argparse's ``type=`` for one word of type ``hint``; named as argparse's "invalid int value" reads."""
    adapter = TypeAdapter(hint)

    def parse(word: str) -> Any:
        try:
            return adapter.validate_python(word, context=FROM_TEXT)
        except ValidationError:
            raise ValueError(word) from None

    parse.__name__ = typing.get_args(hint)[0].__name__ if typing.get_origin(hint) else hint.__name__
    return parse


parse_int = _word_parser(text_type(Count))  # 200000, 200_000 or 2e5


def parse_override(text: str) -> tuple[str, Any]:
    """``--override`` text: ``KEY=VALUE`` (the field set to VALUE, read as its option's word;
    widths separated by spaces or commas) or ``KEY`` (the value of the field's own option).

    Example:
        >>> parse_override("lr-critic=3e-4"), parse_override("policy_delay=3"), parse_override("tau")
        (('lr_critic', 0.0003), ('policy_delay', 3), ('tau', Ellipsis))
        >>> parse_override("batch_size=1.5")
        Traceback (most recent call last):
        ...
        ValueError: --override batch_size=1.5: batch_size must be an integer, got '1.5'
    """
    key, sep, raw = text.partition("=")
    name, types = key.strip().replace("-", "_"), _field_types()
    if name not in types:
        raise ValueError(f"--override {text}: {name!r} is not a config field")
    if not sep:
        return name, ...
    raw = raw.strip()
    words = raw.replace(",", " ").split() if typing.get_origin(types[name]) is tuple else raw
    try:
        return name, TypeAdapter(types[name]).validate_python(words, context=FROM_TEXT)
    except ValidationError as err:
        raise ValueError(f"--override {text}: {describe_error(err, {name: raw}, TD3Config, name)}") from None


def add_config_arguments(parser: argparse.ArgumentParser, defaults: TD3Config) -> None:
    """Add ``--config FILE`` and one ``--kebab-case`` option per :class:`TD3Config` field to ``parser``,
    with its help text and its value in ``defaults`` (a recipe passes its own config). Options
    not given stay absent from the namespace, so :func:`config_from_args` changes only those."""
    group = parser.add_argument_group("TD3 config (defaults shown are this command's)")
    group.add_argument(
        "--config",
        type=Path,
        metavar="FILE",
        help="Start from this config file: JSON, or YAML by its .yaml/.yml suffix (e.g. an earlier run's "
        "config.json), read strictly; options given here override its values. Its resume is ignored "
        "(--resume continues a run), and a sweep sets seed and run_dir itself.",
    )
    types = _field_types()
    for f in dataclasses.fields(TD3Config):
        hint, default = types[f.name], getattr(defaults, f.name)
        text = f.metadata["help"].replace("%", "%%")  # argparse %-formats help
        kwargs: dict[str, Any] = {"dest": f.name, "default": argparse.SUPPRESS}
        if hint is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
            text += f" (default: {'on' if default else 'off'})"
        else:
            if typing.get_origin(hint) is Literal:
                kwargs["choices"] = typing.get_args(hint)
                kwargs["metavar"] = "{" + ",".join(kwargs["choices"]) + "}"
            else:
                many = typing.get_origin(hint) is tuple
                kwargs["type"] = _word_parser(typing.get_args(hint)[0] if many else hint)
                kwargs["nargs"] = "+" if many else None
                kwargs["metavar"] = {"int": "N", "float": "X"}.get(kwargs["type"].__name__, f.name.upper())
            shown = (
                " ".join(map(str, default))
                if isinstance(default, tuple)
                else repr(default)
                if default == ""
                else default
            )
            text += f" (default: {shown})"
        group.add_argument("--" + f.name.replace("_", "-"), help=text, **kwargs)


def _apply_config_file(ns: argparse.Namespace) -> None:
    """Put the values of ``--config FILE`` into ``ns`` where the command line gave none, reading
    the file once per namespace (a command may build its config more than once from ``ns``)."""
    path = getattr(ns, "config", None)
    if path is None or getattr(ns, "config_applied", None) is path:
        return
    with user_errors(FileNotFoundError):
        data = read_config_file(path)
        config = TD3Config.from_dict(data, source=path)  # strict: a ConfigFileError names the file
    # A file says what to train; only --resume says to continue a run (a resumed run's
    # config.json holds resume: true).
    applied = [name for name in data if name != "resume" and not hasattr(ns, name)]
    for name in applied:
        setattr(ns, name, getattr(config, name))
    ns.config_applied = path  # not TD3Config fields: config_from_args ignores them
    ns.config_file_fields = frozenset(applied)


def config_from_args(ns: argparse.Namespace, base: TD3Config) -> TD3Config:
    """``base`` with the config options present in ``ns`` (and ``--config``'s values) applied."""
    _apply_config_file(ns)
    changes = {f.name: getattr(ns, f.name) for f in dataclasses.fields(TD3Config) if hasattr(ns, f.name)}
    return base.replace(**{k: tuple(v) if isinstance(v, list) else v for k, v in changes.items()})


def resolve_config(ns: argparse.Namespace, base: TD3Config) -> TD3Config:
    """:func:`config_from_args`, except that ``--resume`` of an existing run starts from the
    run's saved config (:func:`~td3_rl.trainers.resume.run_config`): only what changes needs giving."""
    from td3_rl.run_folder.state import check_writable_folder

    config = config_from_args(ns, base)
    if config.resume:
        with user_errors(ValueError):  # a name the file system cannot look up
            check_writable_folder(config.resolved_run_dir)
    if config.resume and config.resolved_run_dir.is_dir():
        from td3_rl.trainers.resume import run_config

        with user_errors(ValueError, OSError):
            found = run_config(config.resolved_run_dir, getattr(ns, "from_checkpoint", None))
        if found is not None:
            config = config_from_args(ns, found)
    return config


def check_config(config: TD3Config) -> None:
    """Validate a config's task, its values and its run folder (the env built last: the dearest
    check); a problem is a :class:`CommandError`. The task comes first: a misspelt one also
    missed its recipe's settings, and the values' complaints would hide the real mistake."""
    from td3_rl.envs.tasks import make_env, resolve_env_id
    from td3_rl.run_folder.state import check_writable_folder

    with user_errors(ValueError, ImportError):
        if config.task.strip():  # an empty name is validate()'s to report
            resolve_env_id(config.task)
        config.validate()
        check_writable_folder(config.resolved_run_dir)
        make_env(config.task).close()


def check_output_file(path: Path, what: str) -> None:
    """Refuse an output file that is a folder or cannot be created, before any work is done."""
    from td3_rl.run_folder.state import check_writable_folder

    if path.is_dir():
        raise CommandError(f"{what} {path} is a folder, not a file")
    with user_errors(ValueError):
        check_writable_folder(path.parent, what=f"{what}'s folder")
