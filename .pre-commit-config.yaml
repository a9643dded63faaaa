# pre-commit hooks (pip install pre-commit; pre-commit install): the same ruff and mypy that scripts/test.sh runs,
# from the project's virtualenv, so the hooks check with the project's own versions and settings.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff
        entry: .venv/bin/ruff check
        language: system
        types: [python]
        files: ^(service|model_export|tests|benchmarks|scripts)/
      - id: mypy
        name: mypy
        entry: .venv/bin/mypy
        language: system
        pass_filenames: false
        types: [python]
        files: ^(service|model_export)/
