"""CI runs exactly the README's test command, and that command runs the static checks first."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_ci_runs_the_readme_test_command_with_the_checks():
    readme = (ROOT / "README.md").read_text()
    block = re.search(r"\*\*Install and run the tests\*\*.*?```bash\n(.+?)\n```", readme, re.S)
    assert block, "README.md has no 'Install and run the tests' command"
    command = block.group(1).strip()
    ci = [line for line in (ROOT / ".ci" / "run").read_text().splitlines() if line and not line.startswith("#")]
    assert ci[-1] == command
    assert "bash scripts/check.sh" in command and command.index("check.sh") < command.index("pytest")


def test_the_checks_run_ruff_mypy_and_import_linter():
    check = (ROOT / "scripts" / "check.sh").read_text()
    flat = check.replace('"', "")
    for tool in ("ruff check", "ruff format --check", "mypy", "lint-imports"):
        assert tool in flat, tool
