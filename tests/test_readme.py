"""The README's two set-up commands stay true: CI runs its test command verbatim."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _commands() -> list[str]:
    return [line for line in (ROOT / "README.md").read_text().splitlines() if line.startswith("python3 -m venv .venv")]


def test_readme_has_the_two_setup_commands():
    cmds = _commands()
    assert len(cmds) == 2
    main = next(c for c in cmds if "vpr-sim --preset tiny" in c)
    # the main job recognises with the shipped model in-process, then through the service and its client
    assert "vpr-db eval data/tiny" in main and "vpr-serve" in main and "vpr-query data/tiny" in main
    assert "--no-labels" in main  # RGB-D only: the shipped segmenter labels every frame
    assert any(c.endswith("python -m pytest") for c in cmds)


def test_ci_runs_the_readme_test_command_verbatim():
    test_cmd = next(c for c in _commands() if c.endswith("python -m pytest"))
    ci_lines = (ROOT / ".ci" / "run").read_text().splitlines()
    assert test_cmd in ci_lines


def test_constraints_pin_torch():
    assert "torch==2.13.0" in (ROOT / "constraints.txt").read_text().splitlines()
