"""Layout rules of the code base that a reviewer would otherwise check by hand (issue 17)."""

from __future__ import annotations

import ast
from collections.abc import Iterator
from fnmatch import fnmatch
from pathlib import Path

COORDINATOR = Path(__file__).resolve().parents[1] / "services" / "coordinator"
MAX_LINES = 60  # no function over ~60 lines in the coordinator: each reads in one screen

# Paths under services/coordinator (fnmatch patterns) exempt from the limit: none today.
ALLOWED: tuple[str, ...] = ()


def long_functions(root: Path, max_lines: int = MAX_LINES) -> Iterator[tuple[str, str, int]]:
    """(path relative to root, function name, lines) of every function, method or nested
    function longer than `max_lines` (from `def` to its last line; decorators not counted)."""
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root).as_posix()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                lines = node.end_lineno - node.lineno + 1
                if lines > max_lines:
                    yield rel, node.name, lines


def _allowed(rel: str) -> bool:
    return any(fnmatch(rel, pattern) for pattern in ALLOWED)


def test_no_function_in_the_coordinator_is_over_60_lines() -> None:
    offenders = [
        f"services/coordinator/{rel}: {name} ({lines} lines)"
        for rel, name, lines in long_functions(COORDINATOR)
        if not _allowed(rel)
    ]
    assert not offenders, f"split these into steps (max {MAX_LINES} lines): {offenders}"


def test_the_length_check_counts_def_to_last_line(tmp_path: Path) -> None:
    def body(indent: int, n: int) -> str:
        return "".join(" " * indent + f"x{i} = {i}\n" for i in range(n))

    source = [
        "@decorator\ndef fits():\n", body(4, 59),  # 60 lines (decorator not counted): allowed
        "class C:\n    def long(self):\n", body(8, 60),  # 61
        "    def outer(self):\n        def inner():\n", body(12, 59),  # 61, inner 60
    ]  # fmt: skip
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "m.py").write_text("".join(source))
    found = {(rel, name): n for rel, name, n in long_functions(tmp_path)}
    assert found == {("pkg/m.py", "long"): 61, ("pkg/m.py", "outer"): 61}
    assert not _allowed("cli/demo.py") and not _allowed("tools/conformance.py")
