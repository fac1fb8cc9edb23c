# The same static checks as scripts/test (scripts/lint), with the tools pinned in
# requirements.lock: install once with `.venv/bin/pre-commit install` after scripts/bootstrap.sh.
# The hooks run the project's own .venv tools (language: system), so a commit is checked with
# exactly the versions CI uses, and over the whole tree as CI does (not only the staged files).
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check (fix with .venv/bin/ruff check --fix .)
        entry: .venv/bin/ruff check --output-format concise .
        language: system
        pass_filenames: false
        types_or: [python, pyi, markdown]
      - id: ruff-format
        name: ruff format --check (fix with .venv/bin/ruff format .)
        entry: .venv/bin/ruff format --check --output-format concise .
        language: system
        pass_filenames: false
        types_or: [python, pyi, markdown]
      - id: mypy
        name: mypy (service, firmware_sim; see mypy.ini)
        entry: .venv/bin/mypy
        language: system
        pass_filenames: false
        types_or: [python, pyi]
      - id: lock-current
        name: requirements.lock matches pyproject.toml (fix with scripts/lock)
        entry: scripts/lock --check
        language: system
        pass_filenames: false
        files: ^(pyproject\.toml|requirements-tools\.in|requirements\.lock)$
