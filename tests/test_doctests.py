"""Every docstring example in the package runs."""

from __future__ import annotations

import doctest
import importlib
import pkgutil
import warnings

import pytest

import td3_rl

MODULES = sorted(m.name for m in pkgutil.walk_packages(td3_rl.__path__, "td3_rl.") if m.name != "td3_rl.cli.__main__")


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples_run(name):
    module = importlib.import_module(name)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0, f"{result.failed} doctest failures in {name}"
