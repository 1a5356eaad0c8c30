#!/usr/bin/env python3
"""Move softarm's flat root into subpackages that read like its features (issue 8, item 2).

    python tools/relayout.py            # from the repository root, on a clean tree
    python tools/relayout.py --dry-run  # print the plan, change nothing

One table (`ROOT_MODULES`, `PACKAGES`) says where every module goes. The script

1. refuses to run on a tree with uncommitted changes to tracked files, on a tree already
   moved, or when a module of ``softarm/`` is not in the table (it names each one);
2. rewrites, in every tracked text file (the package, tests, docs, README, examples,
   pyproject, .ci, tools), every reference to a moved module: dotted names
   (``softarm.plant``, ``import softarm.x as y``, ``mock.patch("softarm.x.f")``,
   ``python -m softarm.commands.rig``, Sphinx ``automodule::``), file paths
   (``softarm/plant.py``, ``ROOT / "softarm" / "commands"``), the heads of
   ``from softarm import module`` and of every relative import in the package (kept
   relative when it still resolves to the right module, made absolute otherwise), and the
   relative module names of the lazy table in ``softarm/__init__.py``;
3. ``git mv``s the files (history follows), writes the new packages' ``__init__.py``
   (a docstring, no imports: importing one module of a package loads no other),
   ``softarm/cli/__main__.py`` (``python -m softarm.cli``) and ``docs/migration.md``;
4. rewrites ``LAYERS`` of ``tests/test_imports.py`` to the new names and checks that no
   module changed layer, then checks the new import graph (no missing module, no circle, no
   import of a higher layer) and that every Python file compiles;
5. deletes numba's cache files (``*.nbi``, ``*.nbc``) under ``softarm/``: a moved kernel
   file compiles again anyway, and stale entries name the old paths.

It commits nothing: review ``git status``, run the tests, then commit. Every module keeps its
file name (only its package changes), except ``softarm/cli.py``, which becomes the package
``softarm/cli/__init__.py`` so that ``softarm.cli:main`` (the console script) and
``python -m softarm.cli`` keep their names.
"""

from __future__ import annotations

import argparse
import ast
import importlib.util
import re
import subprocess
import sys
from pathlib import Path

# --------------------------------------------------------------------------------------------
# The table: old module (relative to softarm) -> new module. Reviewed by hand; the layer of
# every module is unchanged (checked below against tests/test_imports.py).
# --------------------------------------------------------------------------------------------

#: modules of the softarm/ root
ROOT_MODULES = {
    # private infrastructure and the Python API stay at the root (_prewarm finds the
    # repository by its own file's depth)
    "_version": "_version",
    "_forking": "_forking",
    "_jit": "_jit",
    "_prewarm": "_prewarm",
    "api": "api",
    "bench": "bench",
    "limits": "limits",
    # the one time-response result type (numpy only, base layer): used by every layer above
    "results": "results",
    # the command line: cli.py becomes the package softarm/cli/ (the commands join it)
    "cli": "cli",
    # model/: the arm (PCC kinematics, Euler-Lagrange dynamics, payloads, references)
    "indices": "model.indices",
    "_series": "model._series",
    "parameters": "model.parameters",
    "kinematics": "model.kinematics",
    "dynamics": "model.dynamics",
    "payloads": "model.payloads",
    "references": "model.references",
    "multisection": "model.multisection",
    "multisection_dynamics": "model.multisection_dynamics",
    "multisection_references": "model.multisection_references",
    # twin/: the simulated rig (regulators, sensors, truth plant, the tick, the simulators)
    "plant": "twin.plant",
    "actuation": "twin.actuation",
    "sensing": "twin.sensing",
    "tick": "twin.tick",
    "rig_description": "twin.rig_description",
    "tracker": "twin.tracker",
    "simulation": "twin.simulation",
    "multisection_sim": "twin.multisection_sim",
    # io/: files in and out
    "logs": "io.logs",
    "outputs": "io.outputs",
    "reports": "io.reports",
    "animate": "io.animate",
    # experiments/: what is run on the twin or the rig
    "study": "experiments.study",
    "robustness": "experiments.robustness",
    "sweep": "experiments.sweep",
    "calibration": "experiments.calibration",
    "validation": "experiments.validation",
    "excitation": "experiments.excitation",
    "metrics": "experiments.metrics",
    "table2": "experiments.table2",
    "multisection_study": "experiments.multisection_study",
}

#: subpackages of softarm/ (each moves whole, file names kept); data/ is not a package
#: (package data, stays)
PACKAGES = {
    "controllers": "control",
    "identification": "experiments.identification",
    "commands": "cli",               # its __init__.py (empty) is removed
    "rig": "rig",                    # the rig interface, protocol, server, loop: stays
    "viewer": "viewer",              # package data (JS, CSS) with its reader: stays
    "presets": "presets",            # package data (rig presets): stays
}

#: the new packages and their docstrings (no imports)
NEW_PACKAGES = {
    "model": "The arm's model: parameters (`Arm`), PCC kinematics, Euler-Lagrange dynamics "
             "with Bouc-Wen\nhysteresis, payloads, reference trajectories, and their "
             "N-section versions.",
    "twin": "The digital twin of the rig: the truth plant (`plant.RigModel`), its pressure "
            "regulators\n(`actuation`), encoders and pressure sensors (`sensing`), the "
            "simulated tracker, the one\nclosed-loop tick every loop runs (`tick`), and the "
            "simulators built on it (`simulation`,\n`multisection_sim`).",
    "io": "Files in and out: experiment logs, output folders, the study's figures and HTML "
          "report,\nanimations.",
    "experiments": "What is run on the twin or the rig: the paper's study, robustness, sweeps, "
                   "calibration,\nidentification, kinematic validation, excitation "
                   "programmes, tracking metrics and the\npaper's Table II.",
}
INIT_TAIL = ("\n\nThis package imports nothing: each module is imported by its own path, so "
             "that importing one\nloads no other.\n")

CLI_MAIN = '''"""``python -m softarm.cli``: the ``softarm`` command."""

import sys

from softarm.cli import main

if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
'''

#: LAYERS of tests/test_imports.py in the new names (the first matching layer decides)
NEW_LAYERS = '''LAYERS = [
    ("base", ["softarm._version", "softarm._forking", "softarm._jit", "softarm.limits",
              "softarm.model", "softarm.twin", "softarm.io", "softarm.experiments",
              "softarm.model._series", "softarm.model.indices", "softarm.experiments.table2",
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
]'''

#: text files rewritten (tracked files with these suffixes, or these names)
TEXT_SUFFIXES = {".py", ".md", ".rst", ".toml", ".txt", ".cfg", ".ini", ".yml", ".yaml",
                 ".json", ".sh", ".js", ".css", ".html"}
TEXT_NAMES = {".ci/run", ".gitignore"}
#: never rewritten: this script (it holds the old names)
SKIP = {"tools/relayout.py"}

README_SECTION = """
## Module layout

The package is laid out by feature: `softarm.model` (the arm: parameters, kinematics,
dynamics, payloads, references, N sections), `softarm.twin` (the simulated rig: plant,
regulators, sensors, the tick, the simulators), `softarm.control` (the controllers),
`softarm.rig` (the rig interface, protocol, server and real-time loop),
`softarm.experiments` (study, robustness, sweeps, calibration, identification, validation),
`softarm.io` (logs, reports, animations) and `softarm.cli` (the commands). `softarm.api` and
the names of `import softarm` are unchanged. Modules kept their file names and moved
package (`softarm.simulation` is now `softarm.twin.simulation`): the table is in
[`docs/migration.md`](docs/migration.md).
"""

DOTTED = re.compile(r"(?<![\w.])softarm((?:\.[A-Za-z_]\w*)+)")
PATH = re.compile(r"(?<![\w.\-])softarm/((?:\w+/)*\w+)(\.py)?")
JOINED = re.compile(r"""(["'])softarm\1((?:\s*/\s*(["'])[\w.\-]+\3)+)""")
FROM_HEAD = re.compile(r"from\s+(\.*[\w.]*)\s+import\b")
MD_FROM = re.compile(r"^(\s*from\s+)(softarm)(\s+import\s+)([\w, ]+)$", re.M)


class Refused(SystemExit):
    def __init__(self, msg: str):
        super().__init__(f"relayout: {msg}")


def git(*args: str, cwd: Path) -> str:
    return subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True,
                          text=True).stdout


# --------------------------------------------------------------------------------------------
# the plan
# --------------------------------------------------------------------------------------------

def plan(repo: Path) -> tuple[dict[str, str], dict[str, str | None]]:
    """(old dotted module -> new dotted module, old file -> new file or None to delete)."""
    tracked = git("ls-files", "softarm", cwd=repo).split()
    modmap: dict[str, str] = {"softarm": "softarm"}
    moves: dict[str, str | None] = {}
    unknown = []
    for f in sorted(tracked):
        parts = f.split("/")[1:]
        if len(parts) == 1:
            name = parts[0]
            if name == "__init__.py":
                continue
            if not name.endswith(".py"):
                unknown.append(f)
                continue
            stem = name[:-3]
            if stem not in ROOT_MODULES:
                unknown.append(f)
                continue
            new = ROOT_MODULES[stem]
            modmap[f"softarm.{stem}"] = f"softarm.{new}"
            dest = ("softarm/cli/__init__.py" if new == "cli"
                    else "softarm/" + new.replace(".", "/") + ".py")
            if dest != f:
                moves[f] = dest
            continue
        top = parts[0]
        if top == "data":
            continue
        if top not in PACKAGES:
            unknown.append(f)
            continue
        newpkg = PACKAGES[top]
        rest = "/".join(parts[1:])
        newfile = "softarm/" + newpkg.replace(".", "/") + "/" + rest
        if f.endswith(".py"):
            sub = rest[:-3].replace("/", ".")
            old = f"softarm.{top}" if sub == "__init__" else f"softarm.{top}.{sub}"
            new = (f"softarm.{newpkg}" if sub == "__init__" else f"softarm.{newpkg}.{sub}")
            modmap[old] = new.removesuffix(".__init__")
            if top == "commands" and rest == "__init__.py":
                text = (repo / f).read_text()
                if ast.parse(text).body and not (len(ast.parse(text).body) == 1 and isinstance(
                        ast.parse(text).body[0], ast.Expr)):
                    raise Refused(f"{f} is not empty: merge it into softarm/cli/__init__.py "
                                  "by hand first")
                moves[f] = None
                continue
        if newfile != f:
            moves[f] = newfile
    if unknown:
        raise Refused("not in the table of tools/relayout.py (add a row to ROOT_MODULES or "
                      "PACKAGES): " + ", ".join(unknown))
    return modmap, moves


def new_name(mod: str, modmap: dict[str, str]) -> str | None:
    """The new dotted name of `mod` (a module, a package, or module.attribute), by its
    longest prefix in the table; None if no prefix is a moved softarm module."""
    parts = mod.split(".")
    for k in range(len(parts), 1, -1):
        head = ".".join(parts[:k])
        if head in modmap:
            return ".".join([modmap[head]] + parts[k:])
    return None


# --------------------------------------------------------------------------------------------
# rewriting
# --------------------------------------------------------------------------------------------

def _resolve(package: str, level: int, module: str | None) -> str:
    base = package.split(".")
    if level > 1:
        base = base[:len(base) - (level - 1)]
    return ".".join(base + ([module] if module else []))


def _package_of(mod: str, path: str) -> str:
    return mod if path.endswith("__init__.py") else mod.rpartition(".")[0]


def rewrite_import_heads(text: str, path: str, old_mod: str | None, new_mod: str | None,
                         new_path: str | None, modmap: dict[str, str], old_modules: set[str],
                         problems: list[str]) -> str:
    """Rewrite the module part of ``from X import ...`` statements that name softarm modules.

    Relative imports (only in the package: `old_mod` given) are kept when they still resolve
    to the moved target from the file's new place, else made absolute."""
    try:
        tree = ast.parse(text)
    except SyntaxError as exc:
        problems.append(f"{path}: not parsed ({exc}); imports not rewritten")
        return text
    lines = text.splitlines(keepends=True)
    edits = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.ImportFrom):
            continue
        if node.level:
            if old_mod is None:
                continue
            target = _resolve(_package_of(old_mod, path), node.level, node.module)
        else:
            target = node.module or ""
            if target != "softarm" and not target.startswith("softarm."):
                continue
        subs = [f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in old_modules]
        if subs:
            heads = {new_name(s, modmap).rpartition(".")[0] for s in subs}
            if len(subs) < len(node.names):
                heads.add(new_name(target, modmap) or target)
            if len(heads) != 1:
                if node.lineno != node.end_lineno or len(subs) < len(node.names):
                    problems.append(f"{path}:{node.lineno}: `from {target} import` names modules"
                                    f" of different new packages ({', '.join(sorted(heads))}): "
                                    "split it by hand")
                    continue
                # one statement per new package, in the order of the names
                groups: dict[str, list[str]] = {}
                for a in node.names:
                    head = new_name(f"{target}.{a.name}", modmap).rpartition(".")[0]
                    groups.setdefault(head, []).append(
                        a.name + (f" as {a.asname}" if a.asname else ""))
                indent = " " * node.col_offset
                stmt = f"\n{indent}".join(f"from {h} import {', '.join(n)}"
                                          for h, n in groups.items())
                edits.append((node.lineno - 1, node.col_offset, node.end_col_offset, stmt))
                continue
            new_head = heads.pop()
        else:
            new_head = new_name(target, modmap)
            if new_head is None:
                if target.split(".")[0] == "softarm" and target not in old_modules:
                    problems.append(f"{path}:{node.lineno}: imports {target}, which does not "
                                    "exist (left as is)")
                continue
        if node.level:
            pkg_new = _package_of(new_mod, new_path)
            if _resolve(pkg_new, node.level, node.module) == new_head:
                continue
        elif node.module == new_head:
            continue
        line = lines[node.lineno - 1]
        m = FROM_HEAD.match(line, node.col_offset)
        if not m:
            problems.append(f"{path}:{node.lineno}: import head not on one line: fix by hand")
            continue
        edits.append((node.lineno - 1, m.start(1), m.end(1), new_head, node.end_lineno - 1))
    for i, a, b, new, *end in sorted(edits, reverse=True):
        first = lines[i]
        lines[i] = first[:a] + new + first[b:]
        # continuation lines aligned with the opening parenthesis stay aligned with it
        paren = first.find("(", b)
        for j in range(i + 1, (end[0] if end else i) + 1):
            lead = len(lines[j]) - len(lines[j].lstrip(" "))
            if paren >= 0 and lead == paren + 1:
                lines[j] = " " * (lead + len(new) - (b - a)) + lines[j].lstrip(" ")
    return "".join(lines)


def rewrite_lazy_table(text: str, modmap: dict[str, str], old_modules: set[str]) -> str:
    """softarm/__init__.py: the relative module names (".parameters") of its lazy table."""
    tree = ast.parse(text)
    lines = text.splitlines(keepends=True)
    edits = []
    for node in ast.walk(tree):
        if (isinstance(node, ast.Constant) and isinstance(node.value, str)
                and re.fullmatch(r"\.\w[\w.]*", node.value)):
            old = "softarm" + node.value
            if old in old_modules and new_name(old, modmap) != old:
                new = "." + new_name(old, modmap).removeprefix("softarm.")
                seg = lines[node.lineno - 1][node.col_offset:node.end_col_offset]
                edits.append((node.lineno - 1, node.col_offset, node.end_col_offset,
                              seg[0] + new + seg[-1]))
    for i, a, b, new in sorted(edits, reverse=True):
        lines[i] = lines[i][:a] + new + lines[i][b:]
    return "".join(lines)


def _new_path_of(parts: list[str], is_file: bool, modmap: dict[str, str],
                 old_files: dict[str, str]) -> list[str] | None:
    """softarm/<parts> (a module file when is_file, else a folder or module) in the new
    layout, as path parts after 'softarm'; None if not moved."""
    dotted = "softarm." + ".".join(parts)
    if is_file and dotted in old_files:
        return old_files[dotted].split("/")[1:]
    for k in range(len(parts), 0, -1):
        head = "softarm." + ".".join(parts[:k])
        if head in modmap and modmap[head] != head:
            rest = parts[k:]
            new = modmap[head].split(".")[1:]
            if head == "softarm.cli" and not rest and is_file:
                return ["cli", "__init__.py"]
            out = new + rest
            if is_file:
                out[-1] += ".py"
            return out
    return None


def rewrite_text(text: str, modmap: dict[str, str], old_files: dict[str, str]) -> str:
    def dotted(m: re.Match) -> str:
        new = new_name("softarm" + m.group(1), modmap)
        return m.group(0) if new is None else new

    def path(m: re.Match) -> str:
        parts = m.group(1).split("/")
        new = _new_path_of(parts, bool(m.group(2)), modmap, old_files)
        if new is None:
            return m.group(0)
        return "softarm/" + "/".join(new)

    def joined(m: re.Match) -> str:
        q = m.group(1)
        parts = re.findall(r"""(["'])([\w.\-]+)\1""", m.group(2))
        names = [p for _, p in parts]
        is_file = names[-1].endswith(".py")
        key = names[:-1] + [names[-1][:-3]] if is_file else names
        new = _new_path_of(key, is_file, modmap, old_files)
        if new is None:
            return m.group(0)
        return " / ".join(f"{q}{p}{q}" for p in ["softarm", *new])

    text = DOTTED.sub(dotted, text)
    text = PATH.sub(path, text)
    return JOINED.sub(joined, text)


def rewrite_md_from(text: str, modmap: dict[str, str], old_modules: set[str],
                    problems: list[str], path: str) -> str:
    """``from softarm import module`` in code blocks of non-Python files."""
    def sub(m: re.Match) -> str:
        names = [n.strip().split(" as ")[0] for n in m.group(4).split(",")]
        mods = [f"softarm.{n}" for n in names if f"softarm.{n}" in old_modules]
        if not mods:
            return m.group(0)
        heads = {new_name(s, modmap).rpartition(".")[0] for s in mods}
        if len(mods) < len(names):
            heads.add("softarm")
        if len(heads) != 1:
            problems.append(f"{path}: `{m.group(0).strip()}` mixes packages: fix by hand")
            return m.group(0)
        return m.group(1) + heads.pop() + m.group(3) + m.group(4)
    return MD_FROM.sub(sub, text)


# --------------------------------------------------------------------------------------------
# layers
# --------------------------------------------------------------------------------------------

def load_test_imports(repo: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, repo / "tests" / "test_imports.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def replace_layers(text: str, block: str) -> str:
    tree = ast.parse(text)
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(
                isinstance(t, ast.Name) and t.id == "LAYERS" for t in node.targets):
            lines = text.splitlines(keepends=True)
            return "".join(lines[:node.lineno - 1]) + block + "\n" + "".join(
                lines[node.end_lineno:])
    raise Refused("tests/test_imports.py has no LAYERS")


def explicit_layers(new_layer: dict[str, str], order: list[str]) -> str:
    out = ["LAYERS = ["]
    for layer in order:
        names = sorted(m for m, lay in new_layer.items() if lay == layer)
        body = ",\n        ".join(f'"{n}"' for n in names)
        out.append(f'    ("{layer}", [\n        {body}]),')
    out.append("]")
    return "\n".join(out)


# --------------------------------------------------------------------------------------------

def migration_md(modmap: dict[str, str]) -> str:
    rows = "\n".join(f"| `{old}` | `{new}` |" for old, new in sorted(modmap.items())
                     if old != new)
    return f"""# Module layout and migration

softarm's modules moved from one flat package into subpackages that follow its features
(issue 8). Every module kept its file name; only its package changed, except
`softarm/cli.py`, which is now the package `softarm/cli/` (the commands of
`softarm/commands/` joined it). Nothing else changed: the same functions, classes and
results.

What did not change:

- `import softarm` and its names (`softarm.Arm`, `softarm.paper`, `softarm.track`, ...);
- `softarm.api`, `softarm.rig` (and its modules), `softarm.cli` and `softarm.cli:main`
  (the `softarm` console script), `python -m softarm.cli`;
- the package data (`softarm/presets/`, `softarm/data/`, `softarm/viewer/`).

Code that imports a module by its old path fails with `ModuleNotFoundError: No module named
'softarm.simulation'`; replace the old path by the new one:

| old module | new module |
|---|---|
{rows}

The packages:

| package | what it holds |
|---|---|
| `softarm.model` | the arm: parameters (`Arm`), PCC kinematics, dynamics, payloads, references, N sections |
| `softarm.twin` | the simulated rig: plant, regulators, sensors, tracker, the tick, the simulators |
| `softarm.control` | the controllers (PDFL, AP, N-section) and their compiled dispatch |
| `softarm.rig` | the rig interface, UDP protocol, rig server, real-time loop, rig experiments |
| `softarm.experiments` | study, robustness, sweeps, calibration, identification, validation, excitation, metrics, Table II |
| `softarm.io` | experiment logs, output folders, reports, animations |
| `softarm.cli` | the `softarm` command |

Modules of a lower layer never import a higher one (`tests/test_imports.py`): base < model <
io < rig < engine (the simulator) < experiments < api < cli.
"""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dry-run", action="store_true", help="print the plan, change nothing")
    ap.add_argument("--repo", type=Path, default=Path(__file__).resolve().parents[1])
    args = ap.parse_args(argv)
    repo = args.repo.resolve()

    if (repo / "softarm" / "model").exists() or not (repo / "softarm" / "simulation.py").exists():
        raise Refused("the tree is moved already (softarm/model/ exists or softarm/simulation.py "
                      "does not): nothing to do")
    dirty = git("status", "--porcelain", "--untracked-files=no", cwd=repo).strip()
    if dirty and not args.dry_run:
        raise Refused("uncommitted changes to tracked files; commit or stash them first:\n"
                      + dirty)
    for pkg in ("model", "twin", "io", "experiments", "control", "cli"):
        if (repo / "softarm" / pkg).exists() and any(
                p.suffix == ".py" for p in (repo / "softarm" / pkg).rglob("*")):
            raise Refused(f"softarm/{pkg}/ holds Python files already")

    modmap, moves = plan(repo)
    old_modules = set(modmap)
    # old module -> its new file
    old_files: dict[str, str] = {}
    file_module: dict[str, str] = {}        # old file -> old module
    for f in git("ls-files", "softarm", cwd=repo).split():
        if not f.endswith(".py"):
            continue
        parts = f[:-3].split("/")
        if parts[-1] == "__init__":
            parts.pop()
        mod = ".".join(parts)
        file_module[f] = mod
        if f in moves and moves[f]:
            old_files[mod] = moves[f]
    for mod in old_modules:
        if mod not in old_files and mod != "softarm" and mod != "softarm.commands":
            old_files.setdefault(mod, next(f for f, m in file_module.items() if m == mod))

    # layers before the move
    old_ti = load_test_imports(repo, "_relayout_old_test_imports")
    old_layer = {}
    for mod in sorted(file_module.values()):
        try:
            old_layer[mod] = old_ti.LAYERS[old_ti.layer_of(mod)][0]
        except LookupError:
            pass
    layer_order = [name for name, _ in old_ti.LAYERS]

    print(f"relayout: {len(moves)} files to move, {sum(v != k for k, v in modmap.items())} "
          "module names change")
    for old, new in sorted(moves.items()):
        print(f"  {old} -> {new or '(removed)'}")
    if args.dry_run:
        return 0

    # 1. rewrite the contents (with the old places known), then move
    problems: list[str] = []
    for old, new in sorted(moves.items()):
        if new and old.endswith(".py") and "__file__" in (repo / old).read_text(encoding="utf-8"):
            problems.append(f"{old} uses __file__ and moves to {new}: check the paths it builds")
    changed = []
    files = [f for f in git("ls-files", cwd=repo).split()
             if (Path(f).suffix in TEXT_SUFFIXES or f in TEXT_NAMES) and f not in SKIP]
    new_texts: dict[str, str] = {}
    for f in sorted(files):
        try:
            text = (repo / f).read_text(encoding="utf-8")
        except (UnicodeDecodeError, FileNotFoundError):
            continue
        new = text
        if f.endswith(".py"):
            old_mod = file_module.get(f)
            new_mod = new_name(old_mod, modmap) if old_mod else None
            new_mod = new_mod or old_mod
            new = rewrite_import_heads(new, f, old_mod, new_mod, moves.get(f) or f, modmap,
                                       old_modules, problems)
            if f == "softarm/__init__.py":
                new = rewrite_lazy_table(new, modmap, old_modules)
        else:
            new = rewrite_md_from(new, modmap, old_modules, problems, f)
        new = rewrite_text(new, modmap, old_files)
        if new != text:
            new_texts[f] = new
            changed.append(f)
    for f, text in new_texts.items():
        (repo / f).write_text(text, encoding="utf-8")

    for old, new in sorted(moves.items()):
        if new is None:
            git("rm", "-q", old, cwd=repo)
            continue
        (repo / new).parent.mkdir(parents=True, exist_ok=True)
        git("mv", old, new, cwd=repo)
    for pkg, doc in NEW_PACKAGES.items():
        init = repo / "softarm" / pkg / "__init__.py"
        init.write_text(f'"""{doc}{INIT_TAIL}"""\n', encoding="utf-8")
    (repo / "softarm" / "cli" / "__main__.py").write_text(CLI_MAIN, encoding="utf-8")
    (repo / "docs" / "migration.md").write_text(migration_md(modmap), encoding="utf-8")
    # the guides' toctree lists the migration page (Sphinx -W fails on a page in none)
    index = repo / "docs" / "index.md"
    itext = index.read_text(encoding="utf-8")
    if "\nmigration\n" not in itext:
        itext = itext.replace("\nrig-protocol\n```", "\nrig-protocol\nmigration\n```", 1)
        if "\nmigration\n" not in itext:
            problems.append("docs/index.md: add `migration` to a toctree by hand")
        index.write_text(itext, encoding="utf-8")
    readme = repo / "README.md"
    rtext = readme.read_text(encoding="utf-8")
    if "## Module layout" not in rtext:
        readme.write_text(rtext.rstrip("\n") + "\n" + README_SECTION, encoding="utf-8")
    # remove the emptied folders (stale __pycache__ only)
    for old in ("controllers", "identification", "commands"):
        d = repo / "softarm" / old
        if d.exists() and not any(p.is_file() and "__pycache__" not in p.parts
                                  for p in d.rglob("*")):
            for p in sorted(d.rglob("*"), reverse=True):
                p.unlink() if p.is_file() else p.rmdir()
            d.rmdir()
    # 2. numba's cache of the package (moved kernels recompile; stale entries name old paths)
    stale = [p for p in (repo / "softarm").rglob("*") if p.suffix in (".nbi", ".nbc")]
    for p in stale:
        p.unlink()

    # 3. layers in the new names; the layer of every module unchanged
    ti_path = repo / "tests" / "test_imports.py"
    ti_text = replace_layers(ti_path.read_text(encoding="utf-8"), NEW_LAYERS)
    ti_path.write_text(ti_text, encoding="utf-8")
    want = {new_name(m, modmap) or m: lay for m, lay in old_layer.items()}
    for pkg in NEW_PACKAGES:
        want[f"softarm.{pkg}"] = "base"
    want["softarm.cli.__main__"] = "cli"

    def mismatches(ti) -> dict[str, tuple[str | None, str]]:
        out = {}
        for mod, lay in sorted(want.items()):
            try:
                got = ti.LAYERS[ti.layer_of(mod)][0]
            except LookupError:
                got = None
            if got != lay:
                out[mod] = (got, lay)
        return out

    new_ti = load_test_imports(repo, "_relayout_new_test_imports")
    bad_map = mismatches(new_ti)
    # modules the table does not list by name (added since it was written): named in their
    # layer, at the head of its list
    extra = {m: lay for m, (got, lay) in bad_map.items() if got is None}
    if extra:
        block = NEW_LAYERS
        for mod, lay in sorted(extra.items(), reverse=True):
            block = block.replace(f'("{lay}", [', f'("{lay}", ["{mod}", ', 1)
        print("relayout: named in LAYERS (not in the hand-written table): "
              + ", ".join(f"{m} ({lay})" for m, lay in sorted(extra.items())))
        ti_path.write_text(replace_layers(ti_path.read_text(encoding="utf-8"), block),
                           encoding="utf-8")
        new_ti = load_test_imports(repo, "_relayout_new_test_imports1")
        bad_map = mismatches(new_ti)
    bad = [f"{m}: {got} (was {lay})" for m, (got, lay) in bad_map.items()]
    if bad:
        print("relayout: the hand-written LAYERS moved modules between layers; writing them "
              "one by one instead:\n  " + "\n  ".join(bad))
        ti_path.write_text(replace_layers(ti_path.read_text(encoding="utf-8"),
                                          explicit_layers(want, layer_order)), encoding="utf-8")
        new_ti = load_test_imports(repo, "_relayout_new_test_imports2")
    unlayered = sorted(m for m in new_ti.import_graph() if m not in want)
    if unlayered:
        problems.append("modules without a layer before the move (add them to LAYERS): "
                        + ", ".join(unlayered))

    # 4. checks of the result
    missing: list = []
    graph = new_ti.import_graph(missing=missing)
    for m, ln, t in missing:
        problems.append(f"{m} line {ln}: imports {t}, which does not exist")
    cyc = new_ti.find_cycle(graph)
    if cyc:
        problems.append("import circle: " + " -> ".join(cyc))
    for m, deps in sorted(graph.items()):
        for t, ln in deps.items():
            try:
                if new_ti.layer_of(t) > new_ti.layer_of(m):
                    problems.append(f"{m} imports the higher {t} (line {ln})")
            except LookupError:
                pass
    for f in git("ls-files", "--cached", "--others", "--exclude-standard", cwd=repo).split():
        if f.endswith(".py") and (repo / f).exists():
            try:
                compile((repo / f).read_text(encoding="utf-8"), f, "exec")
            except SyntaxError as exc:
                problems.append(f"{f}: {exc}")
    # references to old places that none of the rules above rewrote
    leftovers = []
    old_stems = sorted({m.rpartition(".")[2] for m in old_modules if new_name(m, modmap) != m
                        and m.count(".") == 1})
    pat = re.compile(r"(?<![\w.])softarm[./](" + "|".join(map(re.escape, old_stems)) + r")\b")
    for f in git("ls-files", "--cached", "--others", "--exclude-standard", cwd=repo).split():
        if f in SKIP or f == "docs/migration.md" or not (repo / f).is_file():
            continue
        try:
            text = (repo / f).read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        for i, line in enumerate(text.splitlines(), 1):
            if pat.search(line) and not (f == "README.md" and line in README_SECTION):
                leftovers.append(f"{f}:{i}: {line.strip()[:100]}")

    new_files = [f"softarm/{pkg}/__init__.py" for pkg in NEW_PACKAGES]
    new_files += ["softarm/cli/__main__.py", "docs/migration.md", "docs/index.md", "README.md"]
    staged = sorted({moves.get(f) or f for f in changed} | set(new_files) | {
        "tests/test_imports.py"})
    git("add", "--", *staged, cwd=repo)
    print(f"relayout: rewrote {len(changed)} files, moved {len(moves)}, wrote "
          f"{len(NEW_PACKAGES) + 2} new files, deleted {len(stale)} numba cache files")
    if leftovers:
        print("relayout: old module paths left (check by hand):\n  " + "\n  ".join(leftovers))
    if problems:
        print("relayout: PROBLEMS (fix by hand before committing):\n  " + "\n  ".join(problems))
        return 1
    print("relayout: import graph checked (no missing module, no circle, no higher import); "
          "next: python -m pytest -q, then\n  git commit -m 'Move: softarm into model/, twin/, "
          "control/, experiments/, io/, cli/ (no behaviour change)'")
    return 0


if __name__ == "__main__":
    sys.exit(main())
