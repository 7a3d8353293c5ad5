"""The import graph of pvit6d/: acyclic, with the command line on top and the service out of reach.

Every module under pvit6d/ is parsed (nothing is imported): each `import pvit6d...` / `from pvit6d...
import ...` is an edge to the module it names (`from pvit6d.a import b` names `pvit6d.a.b` when that
is a module, else `pvit6d.a`). An import inside a function is a lazy edge: it runs only when the
function does. The CLI's subcommands are lazy edges too: `pvit6d.cli.COMMANDS` names their modules
as strings, imported only when a subcommand is chosen.
"""

from __future__ import annotations

import ast
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "pvit6d"
CLI = "pvit6d.cli"
ENTRY = "pvit6d.__main__"  # `python -m pvit6d`: runs the CLI, so it sits above it
# What the library is made of; every role package builds on the core and none on another role.
ROLES = ("pvit6d.training", "pvit6d.evaluation", "pvit6d.client", "pvit6d.synth")


@dataclass(frozen=True)
class Edge:
    source: str
    target: str
    lazy: bool  # inside a function (or named by a string for importlib): runs only when called
    line: int


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def package_modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _in_function(node: ast.AST, parents: Mapping[ast.AST, ast.AST]) -> bool:
    while node in parents:
        node = parents[node]
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            return True
    return False


def imported_names(source: str, tree: ast.Module, is_package: bool) -> Iterable[tuple[list[str], ast.stmt]]:
    """(candidate target names, most specific first; the import statement) for each import."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield [alias.name], node
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against the importing module's package
                base = source.split(".") if is_package else source.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            for alias in node.names:
                yield [f"{module}.{alias.name}", module], node


def build_graph(modules: Mapping[str, Path]) -> list[Edge]:
    """Edges from each module to every module it imports, pvit6d-internal or `service`."""
    edges = []
    for source, path in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        parents = {child: node for node in ast.walk(tree) for child in ast.iter_child_nodes(node)}
        for candidates, node in imported_names(source, tree, path.name == "__init__.py"):
            target = next((c for c in candidates if c in modules), None)
            if target is None and candidates[-1].split(".")[0] == "service":
                target = candidates[-1]
            if target is not None and target != source:
                edges.append(Edge(source, target, _in_function(node, parents), node.lineno))
    edges.extend(command_edges(modules))
    return edges


def cli_commands(modules: Mapping[str, Path]) -> dict[str, tuple[str, str, str, str]]:
    """`pvit6d.cli.COMMANDS`, read from the source: name -> (help, module, add function, run function)."""
    tree = ast.parse(modules[CLI].read_text(encoding="utf-8"))
    for node in tree.body:
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and node.target.id == "COMMANDS":
            return ast.literal_eval(node.value)
    raise AssertionError(f"{modules[CLI]} has no COMMANDS table")


def command_edges(modules: Mapping[str, Path]) -> list[Edge]:
    return [Edge(CLI, module, True, 0) for _, module, _, _ in cli_commands(modules).values()]


def find_cycle(graph: Mapping[str, Iterable[str]]) -> list[str] | None:
    """A cycle of `graph` (node -> successors) as [a, b, ..., a], or None when it is acyclic."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*path[path.index(nxt):], nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state and (cycle := visit(start)):
            return cycle
    return None


def adjacency(edges: Iterable[Edge]) -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for e in edges:
        graph.setdefault(e.source, set()).add(e.target)
    return graph


def within(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


MODULES = package_modules()
EDGES = build_graph(MODULES)
INTERNAL = [e for e in EDGES if e.target in MODULES]


def _where(e: Edge) -> str:
    return f"{MODULES[e.source].relative_to(REPO)}:{e.line} imports {e.target}{' (lazily)' if e.lazy else ''}"


def test_the_cycle_finder_finds_cycles_and_only_cycles():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"d"}, "c": {"d"}, "d": set()}) is None  # a diamond is no cycle
    assert find_cycle({"x": {"x"}}) == ["x", "x"]
    assert find_cycle({"r": {"a"}, "a": {"b"}, "b": {"c"}, "c": {"b"}}) == ["b", "c", "b"]
    synthetic = [Edge("p.one", "p.two", False, 1), Edge("p.two", "p.one", True, 1)]
    assert find_cycle(adjacency(synthetic)) == ["p.one", "p.two", "p.one"]
    assert find_cycle(adjacency(e for e in synthetic if not e.lazy)) is None


def test_the_graph_is_read_from_the_sources():
    assert any(e.source == "pvit6d.inference" and e.target == "pvit6d.objects" and not e.lazy for e in INTERNAL)
    assert any(e.source == "pvit6d.training.train" and e.target == "pvit6d.models.checkpoint" and e.lazy
               for e in INTERNAL)
    assert any(e.source == "pvit6d.cli.serve" and e.target == "service.__main__" and e.lazy for e in EDGES)
    assert {e.target for e in command_edges(MODULES)} >= {"pvit6d.training.train", "pvit6d.evaluation.evaluate"}


def test_module_level_imports_have_no_cycle():
    cycle = find_cycle(adjacency(e for e in INTERNAL if not e.lazy))
    assert cycle is None, "import cycle at module level: " + " -> ".join(cycle)


def test_no_cycle_even_counting_the_lazy_imports():
    cycle = find_cycle(adjacency(INTERNAL))
    assert cycle is None, "import cycle (lazy imports counted): " + " -> ".join(cycle)


def test_the_cli_is_on_top_nothing_imports_it():
    offenders = [_where(e) for e in INTERNAL
                 if within(e.target, CLI) and not within(e.source, CLI) and e.source != ENTRY]
    assert not offenders, "only the command line itself (and `python -m pvit6d`) may import pvit6d.cli:\n" + "\n".join(
        offenders)


@pytest.mark.parametrize("command", sorted(cli_commands(MODULES)))
def test_every_subcommand_names_a_module_with_its_two_functions(command):
    _, module, add, run = cli_commands(MODULES)[command]
    assert module in MODULES, f"`pvit6d {command}` names {module}, which is no module of pvit6d/"
    assert module != CLI, f"`pvit6d {command}` must live in a module of its own"
    tree = ast.parse(MODULES[module].read_text(encoding="utf-8"))
    functions = {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}
    assert {add, run} <= functions, f"{module} lacks {sorted({add, run} - functions)}"


def test_the_library_never_imports_the_service_but_the_cli_may_when_a_command_runs():
    service = [e for e in EDGES if within(e.target, "service")]
    at_import = [_where(e) for e in service if not e.lazy]
    assert not at_import, "pvit6d/ imports service/ when it is imported:\n" + "\n".join(at_import)
    outside_cli = [_where(e) for e in service if not within(e.source, CLI)]
    assert not outside_cli, "only the command line joins the library to service/:\n" + "\n".join(outside_cli)


def test_roles_build_on_the_core_and_not_on_each_other():
    def role(module: str) -> str | None:
        return next((r for r in ROLES if within(module, r)), None)

    crossing = [_where(e) for e in INTERNAL if not within(e.source, CLI) and e.source != ENTRY
                and role(e.target) is not None and role(e.source) != role(e.target)]
    assert not crossing, "a module imports another role's package (shared code belongs in the core):\n" + "\n".join(
        crossing)
