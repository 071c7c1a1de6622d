# The checks of `make test` before each commit: `pre-commit install` once. Every hook is local
# and calls the tools the test extra installs into .venv (`make .venv/.installed-test`), since
# CI machines here cannot clone hook repositories.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: .venv/bin/python -m ruff check
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format --check
        entry: .venv/bin/python -m ruff format --check
        language: system
        types: [python]
      - id: mypy
        name: mypy (src/)
        entry: .venv/bin/python -m mypy
        language: system
        pass_filenames: false
        files: ^(src/|pyproject\.toml$)
      - id: import-linter
        name: import-linter (the layers, docs/architecture.md)
        entry: .venv/bin/lint-imports --no-cache --no-logo
        language: system
        pass_filenames: false
        files: ^(src/|pyproject\.toml$)
