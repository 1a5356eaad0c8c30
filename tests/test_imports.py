"""The package's import graph: no circles, lower layers never import higher ones, and no
function takes more than 12 positional parameters (issue 8).

The graph is read from the source with `ast` (nothing is imported), and it holds *every*
import: module-level ones and those inside functions and methods (a lazy import is still a
dependency: it only moves the circle from import time to call time).
"""

from __future__ import annotations

import ast
import fnmatch
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "softarm"

#: most positional parameters a function may take (more: name them, or pass a record)
MAX_POSITIONAL = 12

#: layers, lowest first; a module may import its own layer or lower ones only. The first
#: pattern that matches a module decides (fnmatch on the dotted name).
LAYERS = [
    ("base", ["softarm.results", "softarm._version", "softarm._forking", "softarm._jit", "softarm.limits",
              "softarm.model", "softarm.twin", "softarm.io", "softarm.experiments",
              "softarm.model._series", "softarm.model._series_tables", "softarm.model.indices",
              "softarm.experiments.table2",
              "softarm.experiments.metrics", "softarm.twin.tracker", "softarm.io.outputs",
              "softarm.viewer", "softarm.presets", "softarm.rig.protocol",
              "softarm.rig.realtime"]),
    ("model", ["softarm.model.*", "softarm.control", "softarm.control.*",
               "softarm.twin.plant", "softarm.twin.actuation", "softarm.twin.sensing",
               "softarm.twin.tick", "softarm.twin.rig_description",
               "softarm.twin.multisection_sim", "softarm.experiments.excitation"]),
    ("io", ["softarm.io.logs", "softarm.io.reports", "softarm.io.animate",
            "softarm.experiments.validation"]),
    ("rig", ["softarm.rig", "softarm.rig.base", "softarm.rig.server", "softarm.rig.udp",
             "softarm.rig.flood", "softarm.rig.sim_plant", "softarm.rig.policy",
             "softarm.rig.loop", "softarm.rig.loop.*"]),
    ("engine", ["softarm.twin.simulation", "softarm._prewarm"]),
    ("experiments", ["softarm.experiments.identification",
                     "softarm.experiments.identification.*", "softarm.experiments.study",
                     "softarm.experiments.sweep", "softarm.experiments.robustness",
                     "softarm.experiments.calibration", "softarm.rig.experiment",
                     "softarm.experiments.multisection_study"]),
    ("api", ["softarm.api", "softarm.bench"]),
    ("cli", ["softarm.cli", "softarm.cli.*", "softarm"]),
]


def _modules(root: Path = PKG) -> dict[str, Path]:
    mods = {}
    for path in sorted(root.rglob("*.py")):
        parts = list(path.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        mods[".".join(parts)] = path
    return mods


def import_graph(root: Path = PKG, missing: list | None = None) -> dict[str, dict[str, int]]:
    """module -> {imported softarm module: line of the first such import}.

    ``from pkg import name`` is an edge to ``pkg.name`` if that is a module, else to ``pkg``.
    Imports of softarm modules that do not exist are appended to `missing` (module, line,
    target).
    """
    mods = _modules(root)
    graph: dict[str, dict[str, int]] = {m: {} for m in mods}
    for mod, path in mods.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        for node in ast.walk(tree):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[:len(package.split(".")) - node.level + 1]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                subs = [f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in mods]
                targets = subs or [target]
            for t in targets:
                if missing is not None and t.split(".")[0] == "softarm" and t not in mods:
                    missing.append((mod, node.lineno, t))
                # `import softarm.x.y` depends on softarm.x.y (the longest known prefix)
                while t and t not in mods:
                    t = t.rpartition(".")[0]
                if t and t != mod:
                    graph[mod].setdefault(t, node.lineno)
    return graph


def find_cycle(graph: dict[str, dict[str, int]]) -> list[str] | None:
    """One import circle [a, b, ..., a], or None (iterative depth-first search)."""
    colour = dict.fromkeys(graph, 0)           # 0 new, 1 on the stack, 2 done
    for start in sorted(graph):
        if colour[start]:
            continue
        stack = [(start, iter(sorted(graph[start])))]
        colour[start] = 1
        while stack:
            node, it = stack[-1]
            nxt = next(it, None)
            if nxt is None:
                colour[node] = 2
                stack.pop()
            elif colour.get(nxt, 2) == 1:
                path = [n for n, _ in stack]
                return path[path.index(nxt):] + [nxt]
            elif colour.get(nxt, 2) == 0:
                colour[nxt] = 1
                stack.append((nxt, iter(sorted(graph[nxt]))))
    return None


def layer_of(mod: str) -> int:
    for i, (_, patterns) in enumerate(LAYERS):
        if any(fnmatch.fnmatchcase(mod, p) for p in patterns):
            return i
    raise LookupError(f"module {mod} has no layer: add it to LAYERS in tests/test_imports.py")


def test_the_graph_reader_sees_function_level_and_relative_imports():
    # the checks below are only as good as the graph: these edges are known to exist
    g = import_graph()
    assert "softarm.twin.tick" in g["softarm.twin.simulation"]                     # module level, `.`
    assert "softarm.experiments.study" in g["softarm.api"]                           # inside a function
    assert "softarm.control._kernels" in g["softarm.twin.tick"]           # `from .x.y import`
    assert "softarm.twin.plant" in g["softarm.rig.sim_plant"]                 # `from .. import`
    assert "softarm.rig.protocol" in g["softarm.rig.flood"]              # `from pkg import mod`


def test_the_graph_reader_on_a_planted_package(tmp_path):
    root = tmp_path / "softarm"
    (root / "sub").mkdir(parents=True)
    (root / "__init__.py").write_text("")
    (root / "leaf.py").write_text("")
    (root / "sub" / "__init__.py").write_text("from .fit import f\n")
    (root / "sub" / "fit.py").write_text("def f():\n    from .leaf import x\n"
                                         "    from ..leaf import y\n")
    missing: list = []
    g = import_graph(root, missing=missing)
    assert missing == [("softarm.sub.fit", 2, "softarm.sub.leaf")]
    assert g["softarm.sub.fit"] == {"softarm.sub": 2, "softarm.leaf": 3}
    assert find_cycle(g) == ["softarm.sub", "softarm.sub.fit", "softarm.sub"]


def test_find_cycle_finds_a_planted_circle():
    g = {"a": {"b": 1}, "b": {"c": 1}, "c": {"a": 1}, "d": {"a": 1}}
    cyc = find_cycle(g)
    assert cyc is not None and cyc[0] == cyc[-1] and set(cyc) == {"a", "b", "c"}
    assert find_cycle({"a": {"b": 1}, "b": {}, "c": {"a": 1, "b": 1}}) is None


def test_every_import_of_the_package_names_a_module_that_exists():
    # a relative import left unchanged when a module moved into a subpackage
    # (``from .plant import`` in softarm/experiments/identification/) fails only when its function runs
    missing: list = []
    import_graph(missing=missing)
    assert not missing, "\n".join(f"{m} line {ln}: no module {t}" for m, ln, t in missing)


def test_no_import_circles():
    g = import_graph()
    cyc = find_cycle(g)
    assert cyc is None, "import circle: " + " -> ".join(
        f"{a} (line {g[a][b]})" for a, b in zip(cyc, cyc[1:])) + f" -> {cyc[-1]}"


def test_every_module_has_a_layer():
    for mod in import_graph():
        layer_of(mod)


def test_no_module_imports_a_higher_layer():
    g = import_graph()
    bad = [f"{m} ({LAYERS[layer_of(m)][0]}) imports {t} ({LAYERS[layer_of(t)][0]}) at line {ln}"
           for m, deps in g.items() for t, ln in deps.items() if layer_of(t) > layer_of(m)]
    assert not bad, "\n".join(bad)


def _positional(fn: ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda) -> int:
    return len(fn.args.posonlyargs) + len(fn.args.args)


@pytest.mark.parametrize("path", sorted(_modules().values()),
                         ids=lambda p: str(p.relative_to(PKG.parent)))
def test_no_function_takes_more_than_12_positional_parameters(path):
    tree = ast.parse(path.read_text(), filename=str(path))
    bad = [f"{path.relative_to(PKG.parent)}:{n.lineno} {getattr(n, 'name', 'lambda')} takes "
           f"{_positional(n)}" for n in ast.walk(tree)
           if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
           and _positional(n) > MAX_POSITIONAL]
    assert not bad, "\n".join(bad)


def test_no_module_sits_in_a_package_of_a_higher_layer():
    # importing softarm.a.b runs softarm/a/__init__.py first: a module inside a package of a
    # higher layer loads that layer whenever it is imported (why the twin is not in rig/).
    # softarm/rig/__init__.py re-exports the loop and the server, so the rig's protocol and
    # real-time helpers (base) load them too; left so (issue 8), listed here.
    known = {"softarm.rig.protocol", "softarm.rig.realtime"}
    bad = []
    for mod in import_graph():
        parent = mod.rpartition(".")[0]
        while parent not in ("", "softarm"):
            if layer_of(parent) > layer_of(mod) and mod not in known:
                bad.append(f"{mod} ({LAYERS[layer_of(mod)][0]}) is inside {parent} "
                           f"({LAYERS[layer_of(parent)][0]})")
            parent = parent.rpartition(".")[0]
    assert not bad, "\n".join(bad)
