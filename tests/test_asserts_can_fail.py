"""No test asserts something that cannot fail: an ``assert`` on a string,
an f-string or a tuple is always true, and a comparison left standing as
its own statement (an assert's condition continued on the next line without
parentheses) is computed and thrown away. Checked on the tests' syntax
trees, with the scanner itself checked on such lines."""

from __future__ import annotations

import ast
from pathlib import Path

TESTS = Path(__file__).resolve().parent


def defects(source: str) -> list[tuple[int, str]]:
    """(line, what) of every assert that cannot fail and every comparison
    whose result is discarded."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Assert) and isinstance(
            node.test, (ast.Constant, ast.JoinedStr, ast.Tuple)
        ):
            out.append((node.lineno, "assert on a constant, f-string or tuple is always true"))
        elif isinstance(node, ast.Expr) and isinstance(node.value, (ast.Compare, ast.BoolOp)):
            out.append((node.lineno, "comparison computed and discarded"))
    return out


def test_the_scanner_finds_the_defects_it_names():
    bad = 'def t(text):\n    assert f"a"\n    f"b" in text\n    assert (1, "why")\n    x == 1\n'
    assert [line for line, _ in defects(bad)] == [2, 3, 4, 5]
    good = 'def t(text):\n    assert (f"a" f"b") in text, "why"\n    assert text == 1\n'
    assert defects(good) == []


def test_no_test_asserts_what_cannot_fail():
    found = [
        f"{path.relative_to(TESTS)}:{line}: {what}"
        for path in sorted(TESTS.rglob("*.py"))
        for line, what in defects(path.read_text())
    ]
    assert found == []
