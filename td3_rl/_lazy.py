"""Lazy re-exports for package ``__init__`` modules.

A package lists which of its names live in which submodule; a name is imported on
first access, so ``import td3_rl`` (or a worker that needs only an env) stays cheap
and importing one submodule does not pull in its siblings.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any


def lazy_exports(package: str, exports: Mapping[str, str]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``__getattr__`` and ``__dir__`` for ``package`` that resolve ``exports``.

    Args:
        package: the package's ``__name__``.
        exports: public name -> module that defines it (absolute, or relative to
            ``package`` when it starts with a dot).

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
