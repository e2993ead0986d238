"""Structure checks of the library packages, read from the source with :mod:`ast` alone.

Three checks over ``bq``, ``policies``, ``tasks`` and ``bpg`` (nothing of the project is
imported, so a broken module cannot hide a finding):

* **Import cycles** between modules. Every ``import`` counts, at module level or inside a
  function, except those under ``if TYPE_CHECKING:`` (never executed). Relative imports are
  resolved, and ``from pkg import name`` points at the submodule ``pkg.name`` when that is a
  module of the project, else at ``pkg`` itself. Importing ``a.b`` is an edge to ``a.b`` only, not
  to the parent package ``a`` that Python runs first: every submodule would otherwise sit in a
  circle with a package ``__init__`` that re-exports it.
* **Private names across files**: ``from m import _x``, ``m._x`` on an imported project module,
  and imports of a private module (a dotted part ``_x``) from outside its own top-level package
  (``bq._linalg`` may be used anywhere in ``bq``, not from ``tasks``).
* **Long functions**: more than :data:`MAX_FUNCTION_LINES` lines of code, counted without blank
  lines, comment-only lines, decorators and docstrings. A nested function counts in its own right
  and inside the function that holds it.

Run ``python tools/check_structure.py``: it prints what it found and exits 1 if anything was.
"""

from __future__ import annotations

import ast
import io
import sys
import tokenize
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("bq", "policies", "tasks", "bpg")
MAX_FUNCTION_LINES = 60

_NON_CODE_TOKENS = frozenset(
    {
        tokenize.COMMENT,
        tokenize.NL,
        tokenize.NEWLINE,
        tokenize.INDENT,
        tokenize.DEDENT,
        tokenize.ENCODING,
        tokenize.ENDMARKER,
    }
)


@dataclass(frozen=True)
class Module:
    """One source file of the analysed packages.

    Attributes:
        name: Dotted module name (``bq.pg`` for ``bq/pg/__init__.py``).
        path: The file.
        is_package: Whether the file is a package's ``__init__.py``.
    """

    name: str
    path: Path
    is_package: bool

    def display(self, root: Path) -> str:
        """The file's path relative to ``root``, for messages."""
        return self.path.relative_to(root).as_posix()


@dataclass(frozen=True)
class ImportEdge:
    """One imported project module, with the names taken from it.

    Attributes:
        target: Dotted name of the imported module.
        names: Names imported ``from`` it (empty for ``import target``).
        line: Line of the import statement.
        type_checking: Whether the import sits under ``if TYPE_CHECKING:``.
    """

    target: str
    names: tuple[str, ...]
    line: int
    type_checking: bool


def is_private(name: str) -> bool:
    """Whether one identifier is private: a leading underscore, not a dunder."""
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def discover_modules(root: Path = ROOT, packages: tuple[str, ...] = PACKAGES) -> dict[str, Module]:
    """All ``.py`` files of ``packages`` under ``root``, by dotted module name."""
    modules: dict[str, Module] = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            is_package = parts[-1] == "__init__"
            if is_package:
                parts = parts[:-1]
            name = ".".join(parts)
            modules[name] = Module(name=name, path=path, is_package=is_package)
    return modules


def _parse(module: Module) -> ast.Module:
    return ast.parse(module.path.read_text(encoding="utf-8"), filename=str(module.path))


def _is_type_checking(test: ast.expr) -> bool:
    if isinstance(test, ast.Name):
        return test.id == "TYPE_CHECKING"
    return isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"


def _walk_imports(tree: ast.AST) -> Iterator[tuple[ast.Import | ast.ImportFrom, bool]]:
    """Every import statement of ``tree`` (functions included), flagged if type-checking only."""
    stack: list[tuple[ast.AST, bool]] = [(tree, False)]
    while stack:
        node, guarded = stack.pop()
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node, guarded
            continue
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            stack.extend((child, True) for child in node.body)
            stack.extend((child, guarded) for child in node.orelse)
            continue
        stack.extend((child, guarded) for child in ast.iter_child_nodes(node))


def _resolve_base(module: Module, node: ast.ImportFrom) -> str:
    """The absolute module name that ``from ... import`` reads from."""
    if node.level == 0:
        return node.module or ""
    package = module.name.split(".")
    if not module.is_package:
        package = package[:-1]
    if node.level > 1:
        package = package[: len(package) - (node.level - 1)]
    return ".".join([*package, node.module] if node.module else package)


def _project_module(name: str, modules: dict[str, Module]) -> str | None:
    """The longest prefix of ``name`` that is a project module, if any."""
    parts = name.split(".")
    while parts:
        candidate = ".".join(parts)
        if candidate in modules:
            return candidate
        parts.pop()
    return None


def import_edges(module: Module, modules: dict[str, Module]) -> list[ImportEdge]:
    """The project modules that ``module`` imports, one edge per imported module."""
    edges: list[ImportEdge] = []
    for node, guarded in _walk_imports(_parse(module)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                target = _project_module(alias.name, modules)
                if target is not None:
                    edges.append(ImportEdge(target, (), node.lineno, guarded))
            continue
        base = _resolve_base(module, node)
        names_from_base: list[str] = []
        for alias in node.names:
            submodule = f"{base}.{alias.name}"
            if submodule in modules:
                edges.append(ImportEdge(submodule, (), node.lineno, guarded))
            else:
                names_from_base.append(alias.name)
        target = _project_module(base, modules) if base else None
        if names_from_base and target is not None:
            names = tuple(names_from_base) if target == base else ()
            edges.append(ImportEdge(target, names, node.lineno, guarded))
    return edges


def import_graph(modules: dict[str, Module]) -> dict[str, set[str]]:
    """Module name -> the project modules it imports at run time (functions included)."""
    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, module in modules.items():
        for edge in import_edges(module, modules):
            if not edge.type_checking and edge.target != name:
                graph[name].add(edge.target)
    return graph


def _strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components, iteratively, each sorted by name."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    components: list[list[str]] = []
    for start in sorted(graph):
        if start in index:
            continue
        work: list[tuple[str, Iterator[str]]] = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    component: list[str] = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.append(member)
                        if member == node:
                            break
                    components.append(sorted(component))
            elif child not in index:
                index[child] = low[child] = len(index)
                stack.append(child)
                on_stack.add(child)
                work.append((child, iter(sorted(graph[child]))))
            elif child in on_stack:
                low[node] = min(low[node], index[child])
    return components


def _cycle_through(start: str, members: set[str], graph: dict[str, set[str]]) -> list[str]:
    """A shortest import path from ``start`` back to itself inside one component."""
    parents: dict[str, str] = {}
    frontier = [start]
    while frontier:
        following: list[str] = []
        for node in frontier:
            for child in sorted(graph[node] & members):
                if child == start:
                    path = [node]
                    while path[-1] != start:
                        path.append(parents[path[-1]])
                    return [start, *reversed(path[:-1]), start]
                if child not in parents:
                    parents[child] = node
                    following.append(child)
        frontier = following
    return [start]


def find_cycles(root: Path = ROOT) -> list[str]:
    """One line per import circle: its modules and one closed path through them."""
    graph = import_graph(discover_modules(root))
    found: list[str] = []
    for component in _strongly_connected(graph):
        if len(component) < 2:
            continue
        path = _cycle_through(component[0], set(component), graph)
        members = ", ".join(component)
        found.append(f"circle of {len(component)} modules ({members}): {' -> '.join(path)}")
    return sorted(found)


def _top_level(name: str) -> str:
    return name.split(".", 1)[0]


def _private_module_violation(importer: str, target: str) -> bool:
    private = any(is_private(part) for part in target.split("."))
    return private and _top_level(importer) != _top_level(target)


def _module_aliases(tree: ast.Module, module: Module, modules: dict[str, Module]) -> dict[str, str]:
    """Local names bound to project modules (``import a.b as m``, ``from a import b``)."""
    aliases: dict[str, str] = {}
    for node, _ in _walk_imports(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.asname is not None and alias.name in modules:
                    aliases[alias.asname] = alias.name
                elif alias.asname is None and _top_level(alias.name) in modules:
                    aliases[_top_level(alias.name)] = _top_level(alias.name)
            continue
        base = _resolve_base(module, node)
        for alias in node.names:
            if f"{base}.{alias.name}" in modules:
                aliases[alias.asname or alias.name] = f"{base}.{alias.name}"
    return aliases


def _dotted(node: ast.expr) -> list[str] | None:
    parts: list[str] = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if not isinstance(node, ast.Name):
        return None
    parts.append(node.id)
    return parts[::-1]


def _private_attribute_uses(
    tree: ast.Module, module: Module, modules: dict[str, Module]
) -> Iterator[tuple[int, str]]:
    """``m._x`` where ``m`` (or a dotted path from it) names another project module."""
    aliases = _module_aliases(tree, module, modules)
    for node in ast.walk(tree):
        if not isinstance(node, ast.Attribute) or not is_private(node.attr):
            continue
        parts = _dotted(node.value)
        if parts is None or parts[0] not in aliases:
            continue
        target = ".".join([aliases[parts[0]], *parts[1:]])
        if target in modules and target != module.name:
            yield node.lineno, f"{target}.{node.attr}"


def find_private_imports(root: Path = ROOT) -> list[str]:
    """One line per private name or private module taken from another file."""
    modules = discover_modules(root)
    found: list[str] = []
    for name, module in modules.items():
        where = module.display(root)
        for edge in import_edges(module, modules):
            if _private_module_violation(name, edge.target):
                found.append(f"{where}:{edge.line}: imports private module {edge.target}")
            for imported in edge.names:
                if is_private(imported):
                    found.append(f"{where}:{edge.line}: imports {imported} from {edge.target}")
        for line, attribute in _private_attribute_uses(_parse(module), module, modules):
            found.append(f"{where}:{line}: uses {attribute}")
    return sorted(set(found))


def _code_lines(source: str) -> set[int]:
    """Line numbers holding a token other than a comment, a newline or indentation."""
    lines: set[int] = set()
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type not in _NON_CODE_TOKENS:
            lines.update(range(token.start[0], token.end[0] + 1))
    return lines


def _docstring_lines(tree: ast.Module) -> set[int]:
    lines: set[int] = set()
    for node in ast.walk(tree):
        if not isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
            continue
        body = node.body
        if (
            body
            and isinstance(body[0], ast.Expr)
            and isinstance(body[0].value, ast.Constant)
            and isinstance(body[0].value.value, str)
        ):
            lines.update(range(body[0].lineno, (body[0].end_lineno or body[0].lineno) + 1))
    return lines


def _qualified_functions(tree: ast.Module) -> Iterator[tuple[str, ast.AST]]:
    """Every function and method with a dotted name (``Class.method``, ``outer.inner``)."""
    stack: list[tuple[str, ast.AST]] = [("", tree)]
    while stack:
        prefix, node = stack.pop()
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
                qualified = f"{prefix}{child.name}"
                if not isinstance(child, ast.ClassDef):
                    yield qualified, child
                stack.append((f"{qualified}.", child))
            else:
                stack.append((prefix, child))


def find_long_functions(root: Path = ROOT, limit: int = MAX_FUNCTION_LINES) -> list[str]:
    """One line per function with more than ``limit`` lines of code, longest first."""
    found: list[tuple[int, str]] = []
    for module in discover_modules(root).values():
        source = module.path.read_text(encoding="utf-8")
        tree = ast.parse(source, filename=str(module.path))
        code = _code_lines(source) - _docstring_lines(tree)
        for qualified, node in _qualified_functions(tree):
            span = range(node.lineno, (node.end_lineno or node.lineno) + 1)
            count = sum(1 for line in span if line in code)
            if count > limit:
                where = f"{module.display(root)}:{node.lineno}"
                found.append((count, f"{where}: {qualified} has {count} lines of code"))
    return [message for _, message in sorted(found, key=lambda item: (-item[0], item[1]))]


CHECKS = {
    "import circles": find_cycles,
    "private names imported across files": find_private_imports,
    f"functions over {MAX_FUNCTION_LINES} lines of code": find_long_functions,
}


def main(root: Path = ROOT) -> int:
    """Run every check, print the findings, and return 1 if there were any."""
    failed = False
    for title, check in CHECKS.items():
        found = check(root)
        status = f"{len(found)} found" if found else "none"
        print(f"{title}: {status}")
        for line in found:
            print(f"  {line}")
        failed = failed or bool(found)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
