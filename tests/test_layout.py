"""The package's layout: no import circle anywhere in laplace_toolkit (TYPE_CHECKING and function-level imports
included), no module of the curvature package over 350 lines, and a docstring on every public function, class and
method (its own, or one inherited from the class it overrides)."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "laplace_toolkit"
SCOPE = "laplace_toolkit.curvature"


def _modules() -> dict[str, Path]:
    mods = {}
    for p in PACKAGE.rglob("*.py"):
        parts = p.relative_to(PACKAGE.parent).with_suffix("").parts
        mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    return mods


def _imports(name: str, path: Path, mods: dict[str, Path]) -> set[str]:
    """The package modules ``name`` imports, resolving relative imports and ``from pkg import module``."""
    pkg = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            base = pkg
            for _ in range(max(node.level - 1, 0)):
                base = base.rpartition(".")[0]
            mod = (f"{base}.{node.module}" if node.module else base) if node.level else node.module or ""
            for alias in node.names:
                out.add(f"{mod}.{alias.name}" if f"{mod}.{alias.name}" in mods else mod)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return {m for m in out if m in mods and m != name and not name.startswith(m + ".")}


def test_the_package_has_no_import_circle():
    mods = _modules()
    graph = {m: _imports(m, p, mods) for m, p in mods.items()}
    graph = {m: {t for t in ts if t in graph} for m, ts in graph.items()}

    def reaches(start: str, goal: str) -> bool:
        seen, todo = set(), list(graph[start])
        while todo:
            m = todo.pop()
            if m == goal:
                return True
            if m not in seen:
                seen.add(m)
                todo.extend(graph[m])
        return False

    circles = sorted(m for m in graph if reaches(m, m))
    assert len(graph) > 10 and not circles, circles


def test_no_curvature_module_is_over_350_lines():
    sizes = {str(p): len(p.read_text().splitlines()) for m, p in _modules().items() if m.startswith(SCOPE)}
    assert sizes and all(n <= 350 for n in sizes.values()), {p: n for p, n in sizes.items() if n > 350}


def _undocumented() -> list[str]:
    """Public functions, classes and methods of the package without a docstring of their own or one inherited
    through the class hierarchy (``inspect.getdoc``)."""
    import importlib
    import inspect

    missing = []
    for name in sorted(_modules()):
        module = importlib.import_module(name)
        for attr, obj in vars(module).items():
            if attr.startswith("_") or getattr(obj, "__module__", None) != name:
                continue
            if (inspect.isfunction(obj) or inspect.isclass(obj)) and not inspect.getdoc(obj):
                missing.append(f"{name}.{attr}")
            if inspect.isclass(obj):
                missing += [f"{name}.{attr}.{m}" for m, f in vars(obj).items()
                            if not m.startswith("_") and inspect.isfunction(f) and not inspect.getdoc(getattr(obj, m))]
    return missing


def test_every_public_function_and_method_has_a_docstring():
    assert _undocumented() == []


def test_the_docstring_check_finds_an_undocumented_method(monkeypatch):
    import laplace_toolkit.curvature.blocks as blocks

    def bare(self):
        return None

    monkeypatch.setattr(blocks.DiagonalBlock, "bare", bare, raising=False)
    assert _undocumented() == ["laplace_toolkit.curvature.blocks.DiagonalBlock.bare"]
