"""The field types of :class:`~td3_rl.trainers.config.TD3Config`, how their errors read, and config files.

The types are strict (a Python value is never coerced) and carry their ranges;
validated with ``context=FROM_FILE`` an integral float (``1e6``) counts as an
integer, and :func:`text_type` gives the type a command-line word is read as.
"""

from __future__ import annotations

import json
import re
import typing
from pathlib import Path
from typing import Annotated, Any

from annotated_types import Ge, Interval, Le, MinLen
from pydantic import AfterValidator, AllowInfNan, BeforeValidator, Strict, ValidationError, ValidationInfo

from td3_rl.errors import TD3RLError

__all__ = [
    "Count",
    "Number",
    "Flag",
    "Text",
    "Widths",
    "Name",
    "ConfigFileError",
    "FROM_TEXT",
    "FROM_FILE",
    "describe_error",
    "text_type",
    "read_config_file",
    "is_yaml",
    "MAX_SEED",
    "MAX_COUNT",
    "MAX_THREADS",
    "MAX_UPDATES_PER_STEP",
]

MAX_SEED = 2**32 - 1  # seeds are 32-bit: numpy's legacy RNG takes no more
MAX_COUNT = 10**15  # any step count, size or interval beyond this is a typo, not a plan
MAX_THREADS = 1024
MAX_UPDATES_PER_STEP = 1000  # gradient updates per env step; high-UTD methods use 20, at most a few hundred
FROM_TEXT, FROM_FILE = "text", "file"  # validation contexts: a command-line word, a config file's value


class ConfigFileError(TD3RLError, ValueError):
    """A config file or dict that cannot be read as a :class:`TD3Config` (the message names the file)."""


def _integral(value: Any, info: ValidationInfo) -> Any:
    """An integral float of a file (``1e6``) or a word (``2e5``, ``200_000``) as the int it names."""
    if isinstance(value, str) and info.context == FROM_TEXT:
        try:
            return int(value)
        except ValueError:
            number = float(value)  # a ValueError here is pydantic's "not an integer"
            return int(number) if number.is_integer() else value
    if isinstance(value, float) and value.is_integer() and info.context is not None:
        return int(value)
    return value


def _plain_name(name: str) -> str:
    """``name`` if it can name a logger's project or run (empty takes the default)."""
    if len(name) > 128:
        raise ValueError(f"must be at most 128 characters, got {len(name)}")
    bad = sorted({ch for ch in name if ch in "/\\#?%:" or not ch.isprintable()})
    if bad or name.startswith("."):
        raise ValueError(f"must be a plain name (no {' '.join(map(repr, bad)) or 'leading .'}), got {name!r}")
    return name


# The field types: strict (no coercion of Python values), the ranges beside them.
Count = Annotated[int, Strict(), BeforeValidator(_integral), Le(MAX_COUNT)]
Number = Annotated[float, Strict(), AllowInfNan(False)]
Flag = Annotated[bool, Strict()]
Text = Annotated[str, Strict()]
Widths = Annotated[tuple[Annotated[Count, Ge(1)], ...], MinLen(1)]
Name = Annotated[Text, AfterValidator(_plain_name)]


_TYPE_WORDS = {"int": "an integer", "float": "a number", "bool": "true or false", "string": "a string", "tuple": ""}


def describe_error(err: ValidationError, values: dict[str, Any], cls: type, field: str | None = None) -> str:
    """pydantic's first error in validating ``cls`` from ``values`` (or only ``field`` of it)
    as one line: ``<field> must ..., got <value>``.

    A field's ``metadata["must"]`` words its range errors (``"be one or more positive widths"``).
    """
    error = err.errors()[0]
    loc = (field, *error["loc"]) if field else error["loc"]
    name, kind = str(loc[0]), error["type"]
    value, ctx = values.get(name, error["input"]), error.get("ctx") or {}
    meta = cls.__dataclass_fields__[name].metadata
    want = _TYPE_WORDS.get(kind.split("_")[0]) if kind.rsplit("_", 1)[-1] in ("type", "parsing", "float") else None
    if want is not None:
        want = "a list of integers" if len(loc) > 1 or not want else want
        return f"{name} must be {want}, got {value!r}"
    if kind == "value_error":
        return f"{name} {ctx['error']}"
    if kind == "literal_error":
        return f"{name} must be {ctx['expected']}, got {value!r}"
    if kind == "finite_number":
        return f"{name} must be a finite number, got {value!r}"
    must = meta.get("must") or _range(typing.get_type_hints(cls, include_extras=True)[name], ctx)
    return f"{name} must {must}, got {value!r}"


def _range(hint: Any, ctx: dict[str, Any]) -> str:
    """How a field's range reads: ``lie in (0, 1]``, ``be >= 1``, ``be at most 1e+15``."""
    metadata = typing.get_args(hint)[1:]
    interval = next((m for m in metadata if isinstance(m, Interval)), None)
    if interval is not None and (interval.ge, interval.gt) != (None, None) and interval.le is not None:
        low = f"[{interval.ge:g}" if interval.ge is not None else f"({interval.gt:g}"
        return f"lie in {low}, {interval.le:g}]"
    words = {"le": "be at most", "ge": "be >=", "gt": "be >"}
    key = next(k for k in words if k in ctx)
    return f"{words[key]} {ctx[key]:g}"


def text_type(hint: Any) -> Any:
    """``hint`` without its range and strictness: the type a command-line word is read as
    (with ``context=FROM_TEXT``, so ``2e5`` reads as an integer).

    Example:
        >>> from pydantic import TypeAdapter
        >>> TypeAdapter(text_type(Count)).validate_python("2e5", context=FROM_TEXT)
        200000
    """
    if typing.get_origin(hint) is Annotated:
        base, *metadata = typing.get_args(hint)
        kept = [m for m in metadata if isinstance(m, BeforeValidator)]
        return Annotated[(text_type(base), *kept)] if kept else text_type(base)
    if typing.get_origin(hint) is tuple:
        return tuple[text_type(typing.get_args(hint)[0]), ...]
    return hint


# Floats with an exponent that YAML 1.1 reads as text: 1e6, 1.5e5 (it wants a sign: 1.5e+5).
_EXPONENT_FLOAT = re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$")


def _decimal_int(loader: Any, node: Any) -> int:
    """A YAML integer with YAML 1.2's leading zeros (``010`` is 10; YAML 1.1 reads 8); hex,
    binary and base 60 as YAML 1.1 reads them."""
    import yaml

    text = str(loader.construct_scalar(node)).replace("_", "")
    if ":" in text or text.lstrip("+-").startswith(("0b", "0x")):
        return yaml.SafeLoader.construct_yaml_int(loader, node)
    return int(text, 10)


def is_yaml(path: str | Path | None) -> bool:
    return path is not None and Path(path).suffix.lower() in (".yaml", ".yml")


def read_config_file(path: str | Path) -> Any:
    """The parsed content of a JSON or YAML config file (``1e6`` reads as a number in YAML too).

    Raises:
        FileNotFoundError: no such file.
        ConfigFileError: a folder, unreadable, or not valid JSON/YAML; the message names the file.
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
    if not is_yaml(path):
        try:
            return json.loads(text)
        except ValueError as err:
            raise ConfigFileError(f"{path} is not valid JSON: {err}") from None
    import yaml

    class Loader(yaml.SafeLoader):  # YAML 1.2's numbers: 1e6 and 1.5e5 are floats, 010 is ten
        pass

    Loader.add_implicit_resolver("tag:yaml.org,2002:float", _EXPONENT_FLOAT, None)
    Loader.add_constructor("tag:yaml.org,2002:int", _decimal_int)
    try:
        return yaml.load(text, Loader=Loader)  # noqa: S506 - a SafeLoader
    except yaml.YAMLError as err:
        raise ConfigFileError(f"{path} is not valid YAML: {' '.join(str(err).split())}") from None
