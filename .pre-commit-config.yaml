# pre-commit: `pre-commit install` once (in the activated .venv), then every commit runs ruff on
# the staged Python files. The hooks are local and call the ruff that `make install` put in .venv
# (pinned by pyproject.toml's dev extra), so nothing is downloaded when they run.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: ruff check --force-exclude
        language: system
        types_or: [python, pyi]
        require_serial: true
      - id: ruff-format
        name: ruff format
        entry: ruff format --force-exclude
        language: system
        types_or: [python, pyi]
        require_serial: true
