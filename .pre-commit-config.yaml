# pre-commit install   (then every commit runs what `make lint` runs; the settings live in pyproject.toml)
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7
    hooks:
      - id: ruff
      - id: ruff-format
  # mypy needs the package's dependencies (torch, lightning): it runs from the project's .venv (make setup).
  - repo: local
    hooks:
      - id: mypy
        name: mypy
        entry: .venv/bin/mypy
        language: system
        types: [python]
        pass_filenames: false
