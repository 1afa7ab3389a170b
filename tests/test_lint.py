"""The whole tree passes the project's lint (pyproject's [tool.ruff]: style, imports and the complexity limits
C901, PLR0912 and PLR0915) and is formatted; CI runs this, so a change that breaks either does not land."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("ruff") is None, reason="ruff (the dev extra) is not installed"
)


@pytest.mark.parametrize(
    "args", [["check", "--no-cache"], ["format", "--check", "--no-cache"]], ids=["check", "format"]
)
def test_ruff(args):
    out = subprocess.run(
        [sys.executable, "-m", "ruff", *args, "."], cwd=REPO, capture_output=True, text=True, timeout=120, check=False
    )
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]
