"""Running an older checkout of this project beside this one, for the before/after benchmarks
(``bench/service.py --before``, ``bench/training_speed.py --before``)."""

from __future__ import annotations

import os
from pathlib import Path

#: The checkout's packages under the ``vpr`` namespace (an older checkout may lack some).
PACKAGES = ("runtime", "export", "models", "service", "sim", "baselines")


def checkout_env(src: Path | None, tmp: Path) -> dict[str, str]:
    """This process's environment for a child that imports ``vpr`` from the checkout ``src``: its
    packages linked under ``tmp/layout/vpr``, first on ``PYTHONPATH``. ``src`` None: the environment
    as it is (this install)."""
    env = dict(os.environ)
    if src is None:
        return env
    layout = tmp / "layout" / "vpr"
    layout.mkdir(parents=True, exist_ok=True)
    for name in PACKAGES:
        if (src / name).is_dir():
            (layout / name).symlink_to(src / name)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(layout.parent), env.get("PYTHONPATH")) if p)
    return env
