# pre-commit hooks for contributors: `.venv/bin/pre-commit install` once (after
# `bash scripts/setup.sh --test`). Local hooks run the tools of the project's .venv, so nothing
# is downloaded when a hook runs and the versions are the ones CI uses (the `test` extra).
# The same checks as scripts/check.sh; the tests stay with `pytest -m "not slow"`.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: .venv/bin/ruff check --fix
        language: system
        types_or: [python, pyi]
      - id: ruff-format
        name: ruff format
        entry: .venv/bin/ruff format
        language: system
        types_or: [python, pyi]
      - id: mypy
        name: mypy ravla
        entry: .venv/bin/mypy
        language: system
        pass_filenames: false  # the configured packages (pyproject.toml), not the staged files alone
        files: ^ravla/
      - id: lint-imports
        name: import-linter (the layers)
        entry: .venv/bin/lint-imports --no-logo
        language: system
        pass_filenames: false
        files: ^(ravla|packages/ravla-client)/.*\.py$
