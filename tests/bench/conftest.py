"""The benchmark scripts under ``bench/`` are not a package: a test runs one as a program (``bench_script``)
and tests the steps it calls from their ``vpr`` modules."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "bench"


@pytest.fixture(scope="session")
def bench_script() -> Callable[..., subprocess.CompletedProcess]:
    """``run(name, *args)``: ``python bench/NAME.py ARGS`` in a process of its own, its output captured."""

    def run(name: str, *args: str) -> subprocess.CompletedProcess:
        cmd = [sys.executable, str(BENCH / f"{name}.py"), *args]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=900, check=False)

    return run
