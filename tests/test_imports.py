"""The package's structure: no import cycles (late imports included), imports run
downward through the layers of :data:`LAYERS` (README's "Layout"), and the installed
package is complete."""

import ast
import sys
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib

from conftest import ROOT

PACKAGE = ROOT / "apc_drake"
LAYERS = {
    "apc_drake.config": 0, "apc_drake.io": 0, "apc_drake.threads": 0, "apc_drake": 0,
    "apc_drake.yamlcheck": 0, "apc_drake.fields": 0, "apc_drake.provenance": 0,
    "apc_drake.hexarotor": 1, "apc_drake.nmpc": 2, "apc_drake.control": 3,
    "apc_drake.sensing": 3, "apc_drake.analysis": 4, "apc_drake.scenarios": 5,
    "apc_drake.studies": 6, "apc_drake.robot": 6, "apc_drake.cli": 7,
}
"""cli -> studies -> scenarios -> analysis -> control/sensing -> nmpc -> hexarotor -> config."""


def _modules() -> dict:
    mods = {}
    for path in PACKAGE.rglob("*.py"):
        rel = path.relative_to(ROOT).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join(parts)] = path
    return mods


def _imports(name: str, path: Path, modules: dict) -> set:
    """Every apc_drake module that ``name`` imports anywhere in its file."""
    tree = ast.parse(path.read_text())
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[:len(anchor) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base
                       for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in modules:
                t = t.rsplit(".", 1)[0] if "." in t else ""
            if t.startswith("apc_drake") and t != name:
                found.add(t)
    return found


def _layer(module: str) -> int:
    best = None
    for prefix, rank in LAYERS.items():
        if module == prefix or module.startswith(prefix + "."):
            if best is None or len(prefix) > len(best[0]):
                best = (prefix, rank)
    return best[1] if best else 0


def test_no_import_cycles_even_through_late_imports():
    modules = _modules()
    graph = {m: _imports(m, p, modules) for m, p in modules.items()}
    # the graph is real: known edges, late imports (cli's are inside functions) included
    assert "apc_drake.analysis.plots" in graph["apc_drake.scenarios.run"]
    assert "apc_drake.studies.sweep" in graph["apc_drake.cli"]
    state = {}
    cycle = []

    def visit(m, stack):
        state[m] = 1
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                cycle.extend(stack[stack.index(n):] + [n] if n in stack else [m, n])
                return True
            if state.get(n) is None and visit(n, stack + [n]):
                return True
        state[m] = 2
        return False

    for m in sorted(graph):
        if state.get(m) is None and visit(m, [m]):
            break
    assert not cycle, " -> ".join(cycle)


def test_imports_run_downward_through_the_layers():
    modules = _modules()
    upward = []
    for m, p in modules.items():
        if m == "apc_drake":
            continue
        for n in _imports(m, p, modules):
            if n != "apc_drake" and _layer(n) > _layer(m):
                upward.append(f"{m} -> {n}")
    assert not upward, upward


def test_the_detector_sees_a_cycle(tmp_path):
    """The cycle test can fail: two modules importing each other inside functions."""
    a = tmp_path / "a.py"
    a.write_text("def f():\n    from apc_drake.b import g\n")
    b = tmp_path / "b.py"
    b.write_text("def g():\n    import apc_drake.a\n")
    mods = {"apc_drake.a": a, "apc_drake.b": b}
    assert _imports("apc_drake.a", a, mods) == {"apc_drake.b"}
    assert _imports("apc_drake.b", b, mods) == {"apc_drake.a"}


def test_pyproject_lists_every_package():
    """pyproject.toml lists the packages explicitly (models/ is mapped into the package):
    a new subpackage missing from the list would be missing from a wheel."""
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"][
        "packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in PACKAGE.rglob("__init__.py")}
    assert listed == found | {"apc_drake.models"}
    assert (ROOT / "models" / "package.xml").is_file()
