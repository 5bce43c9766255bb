"""Size limits of the quality bar: no class in ``server/`` over 250 lines, no function over 80.

Lines are *lines of code*: physical lines of the node that are not blank,
not comment-only and not part of a docstring (of the function, the class
or any function or class nested in it). Run alone with
``python -m pytest -q tests/test_code_size.py``; to list every size, run
``python tests/test_code_size.py [folder ...]``.

Functions are checked in ``algorithms/``, ``server/`` and ``drivers/``
(:data:`FUNCTION_ROOTS`), classes in ``server/`` (:data:`CLASS_ROOTS`); to
cover another package, add it there.
"""

from __future__ import annotations

import ast
import bisect
import functools
import sys
import tokenize
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FUNCTION_ROOTS = ("algorithms", "server", "drivers")  # no function or method over MAX_FUNCTION lines of code
CLASS_ROOTS = ("server",)  # no class over MAX_CLASS lines of code
MAX_FUNCTION = 80
MAX_CLASS = 250


def _docstring_lines(tree: ast.AST) -> set[int]:
    """Line numbers covered by docstrings (module, class, function) anywhere in ``tree``."""
    lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) \
                    and isinstance(first.value.value, str):
                lines.update(range(first.lineno, first.end_lineno + 1))
    return lines


def _code_lines(path: Path) -> set[int]:
    """Line numbers holding code tokens (not blank, not comment-only)."""
    lines: set[int] = set()
    skip = {tokenize.COMMENT, tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT,
            tokenize.ENDMARKER, tokenize.ENCODING}
    with open(path, "rb") as f:
        for tok in tokenize.tokenize(f.readline):
            if tok.type not in skip:
                lines.update(range(tok.start[0], tok.end[0] + 1))
    return lines


@functools.lru_cache(maxsize=None)
def sizes(path: Path) -> list[tuple[str, str, int, int]]:
    """``(kind, qualified name, first line, lines of code)`` of every class and function in ``path``."""
    tree = ast.parse(path.read_text(), str(path))
    code = sorted(_code_lines(path) - _docstring_lines(tree))
    out = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
                start = min([d.lineno for d in child.decorator_list] + [child.lineno])
                n = bisect.bisect_right(code, child.end_lineno) - bisect.bisect_left(code, start)
                kind = "class" if isinstance(child, ast.ClassDef) else "function"
                out.append((kind, prefix + child.name, child.lineno, n))
                visit(child, f"{prefix}{child.name}.")
            elif isinstance(child, (ast.stmt, ast.excepthandler, ast.match_case)):  # defs are statements
                visit(child, prefix)

    visit(tree, "")
    return out


def _files(roots) -> list[Path]:
    return sorted(p for r in roots for p in (ROOT / r).rglob("*.py") if ".venv" not in p.parts)


def too_big(function_roots=FUNCTION_ROOTS, class_roots=CLASS_ROOTS) -> list[str]:
    """Every function or class over its limit, as ``path:line kind name: n lines``."""
    found = []
    for roots, kind, limit in ((function_roots, "function", MAX_FUNCTION), (class_roots, "class", MAX_CLASS)):
        for path in _files(roots):
            for k, name, line, n in sizes(path):
                if k == kind and n > limit:
                    found.append(f"{path.relative_to(ROOT)}:{line} {kind} {name}: {n} lines of code (limit {limit})")
    return found


def test_counting_skips_docstrings_comments_and_blank_lines(tmp_path):
    src = tmp_path / "m.py"
    src.write_text('class A:\n    """Doc\n    more doc."""\n\n    x = 1  # c\n\n    def f(self):\n'
                   '        """Doc."""\n        # only a comment\n        return (1 +\n                2)\n')
    assert sizes(src) == [("class", "A", 1, 5), ("function", "A.f", 7, 3)]


def test_no_function_or_class_over_its_limit():
    assert too_big() == []


if __name__ == "__main__":
    for p in _files(sys.argv[1:] or FUNCTION_ROOTS):
        for kind, name, line, n in sizes(p):
            print(f"{n:5d}  {kind:8s} {p.relative_to(ROOT)}:{line} {name}")
