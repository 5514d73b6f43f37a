"""The shape the Code map promises: small modules, short functions, in every package and in
the benchmarks."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("daemon", "drivers", "policy", "benchmarks")
MAX_MODULE_LINES = 620  # "~600"
MAX_FUNCTION_LINES = 60
# Declarative tables may be longer (none is, today).
TABLES: set[str] = set()


def _modules() -> list[Path]:
    return sorted(p for folder in FOLDERS for p in (ROOT / folder).rglob("*.py"))


def test_modules_stay_small() -> None:
    """No module over ~600 lines except declarative tables (listed here, each a table)."""
    big = [f"{p.relative_to(ROOT)}: {n} lines" for p in _modules()
           if (n := len(p.read_text(encoding="utf-8").splitlines())) > MAX_MODULE_LINES
           and str(p.relative_to(ROOT)) not in TABLES]
    assert not big, "\n".join(big)


def test_functions_stay_short() -> None:
    long = []
    for path in _modules():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name}: {n} lines")
    assert not long, "\n".join(long)
