"""Layout rules of the code base that a reviewer would otherwise check by hand (issues 17, 28):
small functions, no service importing another, one error base, for services/ and shared/."""

from __future__ import annotations

import ast
import builtins
from collections.abc import Iterator
from fnmatch import fnmatch
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TREE = ("services", "shared")  # the layout rules hold for every module under these
MAX_LINES = 60  # no function over ~60 lines: each reads in one screen

# Functions (path relative to the repo, fnmatch pattern; function name) exempt from the limit,
# each with its reason:
ALLOWED: dict[tuple[str, str], str] = {
    ("services/robot_emulator/physics.py", "integrate_tick"): (
        "one numba-compiled kernel per 1 kHz physics tick: its ~40 local arrays and scalars "
        "stay in registers; split, every part would pass them through a call boundary the "
        "compiler does not always inline"
    ),
}
# Exception classes that do not derive from shared.errors.FlextrackError, with the reason:
NOT_FLEXTRACK: dict[tuple[str, str], str] = {}
BUILTIN_EXCEPTIONS = {n for n in dir(builtins) if isinstance(getattr(builtins, n), type)
                      and issubclass(getattr(builtins, n), BaseException)}  # fmt: skip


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


def _allowed(rel: str, name: str) -> bool:
    return any(fnmatch(rel, path) and name == fn for path, fn in ALLOWED)


def _modules() -> Iterator[tuple[str, ast.Module]]:
    for top in TREE:
        for path in sorted((REPO / top).rglob("*.py")):
            yield path.relative_to(REPO).as_posix(), ast.parse(path.read_text(), str(path))


def test_no_function_in_services_or_shared_is_over_60_lines() -> None:
    offenders = [
        f"{top}/{rel}: {name} ({lines} lines)"
        for top in TREE
        for rel, name, lines in long_functions(REPO / top)
        if not _allowed(f"{top}/{rel}", name)
    ]
    assert not offenders, f"split these into steps (max {MAX_LINES} lines): {offenders}"


def test_every_exemption_is_still_needed() -> None:
    """An exemption whose function got short (or moved) goes too."""
    long = {(f"{top}/{rel}", name) for top in TREE for rel, name, _ in long_functions(REPO / top)}
    assert set(ALLOWED) <= long, set(ALLOWED) - long


def _imported(tree: ast.Module) -> Iterator[str]:
    """Every module name an `import` or `from ... import` anywhere in the file names."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            yield node.module


def test_no_service_imports_another() -> None:
    """services/<a>/ imports nothing of services/<b>/ (module level or inside a function):
    they talk over Zenoh, or run each other as processes (`python -m services.b ...`)."""
    crossings = []
    for rel, tree in _modules():
        parts = rel.split("/")
        own = parts[1] if parts[0] == "services" and len(parts) > 2 else None
        for name in _imported(tree):
            other = name.split(".")
            if other[0] == "services" and len(other) > 1 and other[1] != own:
                crossings.append(f"{rel} imports {name}")
    assert not crossings, crossings


def _import_graph() -> dict[str, set[str]]:
    """module -> the tree's modules it imports anywhere (module level, in a function, under
    TYPE_CHECKING): the graph a reader follows, whatever defers the import at run time."""
    paths = {}
    for top in TREE:
        for path in sorted((REPO / top).rglob("*.py")):
            parts = path.relative_to(REPO).with_suffix("").parts
            paths[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    graph: dict[str, set[str]] = {}
    for module, path in paths.items():
        found = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                found |= {a.name for a in node.names if a.name in paths}
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                for a in node.names:
                    sub = f"{node.module}.{a.name}"
                    found |= {sub} if sub in paths else {node.module} & set(paths)
        graph[module] = found - {module}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while not component or component[-1] != v:
                component.append(stack.pop())
            if len(component) > 1:
                found.append(sorted(component))

    for v in list(graph):
        if v not in index:
            visit(v)
    return found


def test_no_import_cycles() -> None:
    """No two modules import each other, directly or round a loop, even behind a function or
    TYPE_CHECKING (such a cycle is a layering knot the deferred import only hides)."""
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert not cycles(_import_graph())


def _classes() -> list[tuple[str, str, list[str]]]:
    """(file, name, base names) of every class under services/ and shared/."""
    found = []
    for rel, tree in _modules():
        for node in ast.walk(tree):
            if isinstance(node, ast.ClassDef):
                bases = [b.id if isinstance(b, ast.Name) else getattr(b, "attr", "")
                         for b in node.bases]  # fmt: skip
                found.append((rel, node.name, bases))
    return found


def test_every_expected_failure_derives_from_flextrack_error() -> None:
    classes = _classes()
    bases_of: dict[str, list[list[str]]] = {}
    for _, name, bases in classes:
        bases_of.setdefault(name, []).append(bases)

    def reaches(bases: list[str], goal, seen: frozenset = frozenset()) -> bool:
        """Whether a class with these bases derives from one `goal` accepts (by name)."""
        for b in bases:
            if goal(b) or (b not in seen and any(
                reaches(bb, goal, seen | {b}) for bb in bases_of.get(b, [])
            )):  # fmt: skip
                return True
        return False

    exceptions = [
        (rel, n, b) for rel, n, b in classes if reaches(b, BUILTIN_EXCEPTIONS.__contains__)
    ]
    strays = [f"{rel}: {n}" for rel, n, b in exceptions
              if n != "FlextrackError" and not reaches(b, "FlextrackError".__eq__)
              and (rel, n) not in NOT_FLEXTRACK]  # fmt: skip
    assert len(exceptions) > 20 and not strays, f"derive from FlextrackError: {strays}"
    config_errors = [rel for rel, n, _ in classes if n == "ConfigError"]
    assert [r for r in config_errors if (r, "ConfigError") not in NOT_FLEXTRACK] == [
        "shared/errors.py"
    ]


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
    assert not _allowed("services/coordinator/cli/demo.py", "demo")
