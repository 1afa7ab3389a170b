"""The benchmark scripts under ``bench/`` are not a package: each test module loads its script by path."""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import pytest

BENCH = Path(__file__).resolve().parents[2] / "bench"


def _script(name: str) -> Iterator[ModuleType]:
    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up while the script runs
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop(name, None)


@pytest.fixture(scope="module")
def compare() -> Iterator[ModuleType]:
    """``bench/vpr_compare.py``."""
    yield from _script("vpr_compare")


@pytest.fixture(scope="module")
def gen() -> Iterator[ModuleType]:
    """``bench/generalisation.py``."""
    yield from _script("generalisation")
