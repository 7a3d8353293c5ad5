"""The README's two set-up commands and what CI runs: `.ci/run` must call the README's test command,
and the Makefile's default run and reliability run must split the suite by the `reliability` marker."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def setup_commands() -> list[str]:
    text = (REPO / "README.md").read_text()
    block = re.search(r"## Set-up: two commands\n\n```bash\n(.*?)```", text, re.S)
    assert block, "README.md has no '## Set-up: two commands' bash block"
    return [line.split("#")[0].strip() for line in block.group(1).splitlines() if line.strip()]


def make_recipe(target: str) -> list[str]:
    lines = (REPO / "Makefile").read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(f"{target}:"))
    recipe = []
    for line in lines[start + 1:]:
        if not line.startswith("\t"):
            break
        recipe.append(line.strip())
    return recipe


def test_readme_has_exactly_two_setup_commands_serve_and_test():
    assert setup_commands() == ["make serve", "make test"]


def test_ci_runs_the_readme_test_command_then_the_reliability_suite():
    ci = [line.strip() for line in (REPO / ".ci" / "run").read_text().splitlines()
          if line.strip() and not line.lstrip().startswith("#")]
    test_command = setup_commands()[1]
    assert test_command in ci and "make test-reliability" in ci
    assert ci.index(test_command) < ci.index("make test-reliability")
    assert "set -euo pipefail" in ci  # a failing step fails CI


def test_the_default_run_excludes_the_reliability_suite_which_its_own_target_runs():
    default = " ".join(make_recipe("test"))
    reliability = " ".join(make_recipe("test-reliability"))
    assert '-m "not reliability"' in default and "ruff check" in default
    assert "-m reliability tests/reliability" in reliability
    for target in ("test", "test-reliability"):
        prerequisites = next(line for line in (REPO / "Makefile").read_text().splitlines()
                             if line.startswith(f"{target}:"))
        assert "system-deps" in prerequisites  # apt-get packages installed by the target itself


def test_every_reliability_test_module_carries_the_marker():
    for path in sorted((REPO / "tests" / "reliability").glob("test_*.py")):
        assert "pytestmark = pytest.mark.reliability" in path.read_text(), path.name
