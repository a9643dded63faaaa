"""Code comments and docstrings say what code does and why, never what it measured once (CONTRIBUTING.md):
no date and no figure in milliseconds or per cent in those of ``service/`` and ``model_export/``, except the
definitions and parameters listed below (a figure that defines what the code does is not a measurement)."""

from __future__ import annotations

import ast
import io
import re
import tokenize
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATE = re.compile(r"\b20\d\d-\d\d-\d\d\b")
FIGURE = re.compile(r"\b\d+(?:[.,]\d+)?\s?(?:ms|%)(?!\w)")
# (file, text of the line) where a figure is a definition or a parameter of the code, not a measurement.
DEFINITIONS = {
    ("model_export/bop_files.py", "at least 10 % visible"),  # BOP19's target rule
    ("model_export/bop_files.py", "10 % and the other below"),
    ("model_export/bop_files.py", "by more than 1 ms"),  # the CSV check's tolerance
    ("model_export/synthetic_eval.py", "within 10 % of it"),  # the metric reported
    ("model_export/data_queries.py", "~45 % of the image"),  # the camera distance's geometry
    ("model_export/data_queries.py", "~20-70 % of the image"),  # the query cameras' parameters
    ("model_export/data.py", "~30 % of the silhouette"),  # the augmentation recipe's parameters
    ("model_export/data.py", "±10 %)"),
    ("model_export/data_sources.py", "~25 % procedural"),
    ("model_export/data_sources.py", "±~35 %)"),
}


def comment_lines(path: Path) -> list[tuple[int, str]]:
    """(line, text) of every comment and docstring line of a Python file."""
    source = path.read_text()
    lines = [(token.start[0], token.string) for token in tokenize.generate_tokens(io.StringIO(source).readline)
             if token.type == tokenize.COMMENT]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and isinstance(first.value.value, str):
                lines += [(first.lineno + k, text) for k, text in enumerate(first.value.value.splitlines())]
    return lines


def lab_notes(paths: list[Path], root: Path = ROOT) -> list[str]:
    """``file:line: text`` of each comment or docstring line with a date or a figure not in DEFINITIONS."""
    found = []
    for path in paths:
        relative = path.relative_to(root).as_posix()
        for line, text in sorted(comment_lines(path)):
            if not (DATE.search(text) or FIGURE.search(text)):
                continue
            if any(relative == file and phrase in text for file, phrase in DEFINITIONS):
                continue
            found.append(f"{relative}:{line}: {text.strip()}")
    return found


def test_no_comment_or_docstring_quotes_a_measurement_or_a_date():
    paths = sorted(p for folder in ("service", "model_export") for p in (ROOT / folder).rglob("*.py"))
    assert lab_notes(paths) == []


def test_the_check_finds_a_date_and_a_figure(tmp_path):
    sample = tmp_path / "sample.py"
    sample.write_text('"""Fast: 12.5 ms a query."""\n\nX = 1  # chosen 2026-12-21\nY = 2  # 40 % of 8\nZ = 3  # 40 of 8\n')
    found = lab_notes([sample], root=tmp_path)
    assert [line.split(": ", 1)[0] for line in found] == ["sample.py:1", "sample.py:3", "sample.py:4"]
