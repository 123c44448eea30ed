"""The package's layout: no import circle (lazy imports counted), one export list."""

import ast
from pathlib import Path

import dmtjax

PACKAGE = Path(dmtjax.__file__).parent


def _module(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _exists(name: str) -> bool:
    base = PACKAGE.parent / name.replace(".", "/")
    return base.with_suffix(".py").exists() or (base / "__init__.py").exists()


def import_graph() -> dict[str, set[str]]:
    """Module -> the package modules it imports anywhere in its code (function bodies too),
    except under ``if TYPE_CHECKING:``."""
    graph = {}
    for path in PACKAGE.rglob("*.py"):
        name, tree = _module(path), ast.parse(path.read_text())
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        typing_only = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If)
                       and "TYPE_CHECKING" in ast.unparse(node.test) for n in ast.walk(node)}
        out = graph.setdefault(name, set())
        for node in ast.walk(tree):
            if id(node) in typing_only:
                continue
            if isinstance(node, ast.ImportFrom):
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + [node.module] if node.module else base) \
                    if node.level else node.module
                for alias in node.names:
                    full = f"{target}.{alias.name}"
                    out.add(full if _exists(full) else target)
            elif isinstance(node, ast.Import):
                out.update(a.name for a in node.names)
        out.intersection_update(n for n in out if n.split(".")[0] == "dmtjax" and n != name)
    return graph


def cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle of ``graph`` (depth-first search), or None."""
    state, stack = {}, []

    def visit(node):
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == "open":
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        state[node] = "done"
        stack.pop()
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_no_import_circle():
    graph = import_graph()
    assert "dmtjax._smoothing.cpu" in graph["dmtjax._smoothing.problem"]  # the graph sees edges
    assert cycle(graph) is None, " -> ".join(cycle(graph))


def test_the_cycle_finder_finds_one():
    assert cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert cycle({"a": {"b"}, "b": set()}) is None


def test_one_export_list():
    """``__all__`` is read from the typed import block; every name resolves to what it names."""
    block = next(n for n in ast.parse((PACKAGE / "__init__.py").read_text()).body
                 if isinstance(n, ast.If))
    names = [a.asname or a.name for node in block.body for a in node.names]
    assert sorted(dmtjax.__all__) == sorted(names)
    assert dmtjax.relax.__module__ == "dmtjax._smoothing.relax"
    assert dmtjax.criteria.__name__ == "dmtjax.criteria"
