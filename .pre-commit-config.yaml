# Local hooks only: they run the ruff and mypy that `make setup` installed into .venv (the
# versions and settings `make lint` and CI use), so nothing is downloaded.
# Enable once per clone: .venv/bin/pre-commit install
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: .venv/bin/ruff check --force-exclude
        language: system
        types: [python]
      - id: mypy
        name: mypy (whole package, as configured in pyproject.toml)
        entry: .venv/bin/mypy
        language: system
        types: [python]
        pass_filenames: false
