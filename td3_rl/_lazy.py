"""Lazy re-exports for package ``__init__`` modules: a name is imported on first access."""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any


def lazy_exports(package: str, exports: Mapping[str, str]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``__getattr__`` and ``__dir__`` for ``package`` that resolve ``exports``.

    ``exports`` maps each public name to the module that defines it (absolute, or
    relative to ``package`` when it starts with a dot).

    Example:
        >>> getattr_, dir_ = lazy_exports("td3_rl.objectives", {"TD3Loss": ".td3"})
        >>> getattr_("TD3Loss").__name__, dir_()
        ('TD3Loss', ['TD3Loss'])
    """

    def __getattr__(name: str) -> Any:
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(importlib.import_module(module, package), name)

    def __dir__() -> list[str]:
        return sorted(exports)

    return __getattr__, __dir__
