"""The folder rules of docs/ARCHITECTURE.md, read from the source: which folder may import
which, where the CAN, Zenoh and Rerun libraries may be imported, and no import cycle among the
project's modules. Imports inside functions count as much as those at the top of a file: a
lazy import is still a dependency.

The checker is exercised on small synthetic trees first, so that a rule that can no longer fail
is noticed.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("hil", "drivers", "sim_target", "dashboards")
LIBS = ("can", "canopen", "zenoh", "rerun")

# Unit of a module: a sub-package of hil, a top-level module of hil, or a whole package.
HIL_FOLDERS = ("robot", "control", "data", "telemetry", "rig", "science", "commands")

# unit -> units of ours it may import (itself always allowed)
ALLOWED: dict[str, set[str]] = {
    "hil": set(),  # hil/__init__.py: the version
    "hil.config": set(),
    "hil.ports": set(),
    "hil.procs": set(),
    "hil.plugins": set(),
    "hil.robot": {"hil.plugins"},
    "hil.data": {"hil", "hil.procs"},  # hil.procs: the finalizer child dies with its parent
    "hil.control": {"hil.robot", "hil.data", "hil.plugins"},
    "hil.telemetry": {"hil.data", "hil", "hil.procs"},
    "hil.rig": {
        "hil", "hil.config", "hil.ports", "hil.procs", "hil.robot", "hil.control", "hil.data",
        "hil.telemetry", "drivers", "sim_target", "hil.plugins",
    },
    "hil.science": {"hil", "hil.config", "hil.ports", "hil.robot", "hil.control", "hil.data", "hil.rig"},
    "hil.commands": {
        "hil", "hil.config", "hil.ports", "hil.procs", "hil.robot", "hil.control", "hil.data",
        "hil.telemetry", "hil.rig", "hil.science", "hil.cli", "drivers", "sim_target", "dashboards",
        "hil.plugins",
    },
    "hil.cli": {"hil", "hil.commands"},
    "hil.__main__": {"hil.cli", "hil.procs"},
    "drivers": set(),
    "sim_target": {"hil", "hil.config", "hil.control", "hil.robot", "hil.procs", "drivers"},
    "dashboards": {"hil", "hil.data", "hil.robot", "hil.telemetry", "hil.ports"},
}  # fmt: skip
# unit -> libraries it must not import
FORBIDDEN_LIBS: dict[str, set[str]] = {
    "hil": set(LIBS),
    "hil.config": set(LIBS),
    "hil.ports": set(LIBS),
    "hil.procs": set(LIBS),
    "hil.plugins": set(LIBS),
    "hil.robot": set(LIBS),
    "hil.control": set(LIBS),
    "hil.data": set(LIBS),
    "hil.science": set(LIBS),
    "hil.telemetry": {"can", "canopen", "rerun"},
    "hil.rig": {"rerun"},
    "drivers": {"zenoh", "rerun"},
    "sim_target": {"zenoh", "rerun"},
}
# Only these modules of hil.telemetry talk to Zenoh (and so may import it).
ZENOH_IN_TELEMETRY = {"hil.telemetry.link", "hil.telemetry.relay"}
# The one module allowed to import dashboards.
DASHBOARD_IMPORTERS = {"hil.commands.dashboard"}


@dataclass(frozen=True)
class Import:
    importer: str  # dotted module name
    target: str  # dotted name as written (resolved to a module of ours where it is one)
    line: int


def module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def collect(root: Path, packages: tuple[str, ...]) -> tuple[set[str], list[Import]]:
    """Every module of ours and every import statement in them (anywhere in the file)."""
    modules: set[str] = set()
    imports: list[Import] = []
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            name = module_name(root, path)
            modules.add(name)
            is_pkg = path.name == "__init__.py"
            tree = ast.parse(path.read_text(), str(path))
            for node in ast.walk(tree):
                if isinstance(node, ast.Import):
                    imports += [Import(name, a.name, node.lineno) for a in node.names]
                elif isinstance(node, ast.ImportFrom):
                    base = node.module or ""
                    if node.level:
                        anchor = name.split(".") if is_pkg else name.split(".")[:-1]
                        anchor = anchor[: len(anchor) - (node.level - 1)]
                        base = ".".join([*anchor, base] if base else anchor)
                    # `from a.b import c`: c may be a module of ours or a name in a.b
                    imports += [Import(name, f"{base}.{a.name}", node.lineno) for a in node.names]
                    imports.append(Import(name, base, node.lineno))
    return modules, imports


def resolve(target: str, modules: set[str]) -> str | None:
    """The module of ours that `target` names (the longest prefix that is one), or None."""
    parts = target.split(".")
    for n in range(len(parts), 0, -1):
        cand = ".".join(parts[:n])
        if cand in modules:
            return cand
    return None


def unit_of(module: str) -> str:
    parts = module.split(".")
    if parts[0] != "hil":
        return parts[0]
    if len(parts) == 1:
        return "hil"
    if parts[1] in HIL_FOLDERS:
        return f"hil.{parts[1]}"
    return f"hil.{parts[1]}"  # a top-level module of hil: config, ports, cli, __main__


def violations(root: Path, packages: tuple[str, ...] = PACKAGES) -> list[str]:
    modules, imports = collect(root, packages)
    out: list[str] = []
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for imp in imports:
        src_unit = unit_of(imp.importer)
        where = f"{imp.importer} (line {imp.line})"
        ours = resolve(imp.target, modules)
        if ours is None:
            lib = imp.target.split(".")[0]
            if lib in FORBIDDEN_LIBS.get(src_unit, set()):
                out.append(f"{where} imports the library {lib!r}, forbidden in {src_unit}")
            if lib == "zenoh" and src_unit == "hil.telemetry" and imp.importer not in ZENOH_IN_TELEMETRY:
                out.append(f"{where} imports zenoh: only {sorted(ZENOH_IN_TELEMETRY)} talk to Zenoh")
            continue
        if ours == imp.importer:
            continue
        graph[imp.importer].add(ours)
        dst_unit = unit_of(ours)
        if dst_unit == src_unit:
            continue
        if dst_unit not in ALLOWED.get(src_unit, set()):
            out.append(f"{where} imports {ours}: {src_unit} may not import {dst_unit}")
        if dst_unit == "dashboards" and imp.importer not in DASHBOARD_IMPORTERS:
            out.append(f"{where} imports {ours}: only {sorted(DASHBOARD_IMPORTERS)} import dashboards")
    out += [f"import cycle: {' -> '.join([*c, c[0]])}" for c in cycles(graph)]
    return sorted(set(out))


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each as a list."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    counter = 0

    def visit(v: str) -> None:
        nonlocal counter
        index[v] = low[v] = counter
        counter += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


# ----------------------------------------------------------------------------- the checker
def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return tmp_path


BASE = {
    "hil/__init__.py": "",
    "hil/robot/__init__.py": "",
    "hil/robot/model.py": "import numpy\n",
    "hil/control/__init__.py": "",
    "hil/control/loop.py": "from hil.robot import model\n",
    "drivers/__init__.py": "",
    "drivers/bus.py": "import can\n",
}


def test_checker_accepts_a_clean_tree(tmp_path: Path) -> None:
    root = _tree(tmp_path, BASE)
    assert violations(root, ("hil", "drivers")) == []


@pytest.mark.parametrize(
    ("rel", "text", "expected"),
    [
        ("hil/control/can_loop.py", "import can\n", "imports the library 'can', forbidden in hil.control"),
        ("hil/robot/lazy.py", "def f():\n    import zenoh\n", "imports the library 'zenoh'"),
        ("hil/robot/up.py", "from hil.control import loop\n", "hil.robot may not import hil.control"),
        ("drivers/up.py", "from hil.robot.model import x\n", "drivers may not import hil.robot"),
        ("hil/control/rel.py", "from ..robot import model\nimport can.interfaces\n", "forbidden"),
    ],
)
def test_checker_finds_a_forbidden_import(tmp_path: Path, rel: str, text: str, expected: str) -> None:
    root = _tree(tmp_path, {**BASE, rel: text})
    found = violations(root, ("hil", "drivers"))
    assert any(expected in v for v in found), found


def test_checker_finds_a_cycle_even_through_a_lazy_import(tmp_path: Path) -> None:
    files = {
        **BASE,
        "drivers/a.py": "from drivers.b import thing\n",
        "drivers/b.py": "def f():\n    from drivers import a\n",
    }
    found = violations(_tree(tmp_path, files), ("hil", "drivers"))
    assert "import cycle: drivers.a -> drivers.b -> drivers.a" in found, found


def test_relative_imports_resolve_to_our_modules(tmp_path: Path) -> None:
    files = {**BASE, "hil/robot/up.py": "from ..control import loop\n"}
    found = violations(_tree(tmp_path, files), ("hil", "drivers"))
    assert any("hil.robot may not import hil.control" in v for v in found), found


# ----------------------------------------------------------------------------- the project
def test_every_module_belongs_to_a_unit_with_rules() -> None:
    modules, _ = collect(ROOT, PACKAGES)
    unknown = sorted(m for m in modules if unit_of(m) not in ALLOWED)
    assert unknown == [], f"modules outside every folder rule (add the folder to ALLOWED): {unknown}"


def test_the_project_keeps_its_folder_rules_and_has_no_import_cycle() -> None:
    found = violations(ROOT)
    assert found == [], "\n".join(found)
