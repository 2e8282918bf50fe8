"""The package layout (docs/architecture.md): the import graph of clvox, imports inside functions
included, has no cycle; the plain data in clvox.types imports no device code, not even through
another module; a stage's numpy reference never reaches its OpenCL or GL build; no module imports
another's private names; no module is longer than 700 lines."""
import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "clvox"
DEVICE = ("pyopencl", "moderngl", "clvox.cl", "clvox.gl")
MAX_LINES = 700


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


MODULES = _modules()


def _imports(name: str, path: Path) -> list[tuple[str, list[str], int]]:
    """(imported module, names taken from it, line) for every import statement of a module,
    at module level and inside functions and classes."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(a.name, [], node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module != "__future__":
            base = package.split(".")
            if node.level:
                base = base[:len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            out.append((target, [a.name for a in node.names], node.lineno))
    return out


def _graph() -> dict[str, set[str]]:
    """clvox module -> the clvox modules it imports; ``from package import submodule`` counts as
    an import of the submodule."""
    graph = {}
    for name, path in MODULES.items():
        edges = set()
        for target, names, _ in _imports(name, path):
            if target in MODULES:
                edges.add(target)
            edges.update(f"{target}.{n}" for n in names if f"{target}.{n}" in MODULES)
        graph[name] = edges - {name}
    return graph


GRAPH = _graph()


def _reach(start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        for nxt in GRAPH[todo.pop()]:
            if nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    return seen


def _cycle() -> list[str] | None:
    """One import cycle, as a list of modules, or None."""
    state, stack = {}, []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for n in sorted(GRAPH[m]):
            if state.get(n) == 1:
                return stack[stack.index(n):] + [n]
            if n not in state:
                found = visit(n)
                if found:
                    return found
        state[m] = 2
        stack.pop()
        return None

    for m in sorted(GRAPH):
        if m not in state:
            found = visit(m)
            if found:
                return found
    return None


def test_the_graph_sees_function_level_imports():
    assert "clvox.voxelizer.gl" in GRAPH["clvox.voxelizer"]  # imported inside voxelize()
    assert "clvox.sorting" in GRAPH["clvox.compositor.opencl"]  # imported inside sort_pairs()


def test_no_import_cycle():
    cycle = _cycle()
    assert cycle is None, " -> ".join(cycle)


@pytest.mark.parametrize("module", [m for m in MODULES if m.startswith("clvox.types")])
def test_types_import_no_device_code(module):
    for m in [module, *_reach(module)]:
        for target, _, line in _imports(m, MODULES[m]):
            assert not target.startswith(DEVICE), f"{m}:{line} imports {target} (reached from {module})"


@pytest.mark.parametrize("module", [m for m in MODULES if m.endswith(".numpy")])
def test_numpy_references_never_reach_their_builds(module):
    stage = module.rpartition(".")[0]
    builds = {f"{stage}.opencl", f"{stage}.gl"}
    assert not builds & ({module} | _reach(module)), f"{module} reaches {sorted(builds & _reach(module))}"


def test_no_module_imports_private_names_of_another():
    bad = [f"{m}:{line} takes {n} from {target}" for m, path in MODULES.items()
           for target, names, line in _imports(m, path) if target.startswith("clvox")
           for n in names if n.startswith("_") and not n.startswith("__")]
    assert not bad, bad


def test_no_module_is_longer_than_700_lines():
    long = {m: n for m, p in MODULES.items() if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, long
