"""The package's import structure: no import cycles, and the layers import only downwards.

    config <- sim <- wrappers <- learning <- bridge <- cli

A module may import its own layer and the layers to its left. ``sim`` uses nothing of
Gymnasium, PettingZoo, SB3 or torch (nor does ``config``, below it); ``wrappers`` nothing of
SB3 or torch; no layer below ``bridge`` anything of the HTTP stack (FastAPI, uvicorn, httpx).
The root package ``gantry_sb3`` (a lazy facade: ``gantry_sb3.MaskedDQN``) and ``__main__`` sit
on top and are imported by no module of the package.

Every ``import`` statement counts, also those inside functions (lazy imports) and under
``TYPE_CHECKING``: a lazy import still ties the two modules together, and an import cycle made
of lazy imports is still a cycle (``cli.py`` and ``plots.py`` were one, through ``fail``). A
package's ``__init__`` counts when it is imported by name (``from gantry_sb3.wrappers import
GlobalView``), not merely because Python runs it before a submodule.

Run as a script (``python tests/test_layers.py``) to print every import cycle and upward import.
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# Package name -> its source folder (wrappers/ is installed as gantry_sb3.wrappers).
SOURCES = {"gantry_sb3": ROOT / "gantry_sb3", "gantry_sb3.wrappers": ROOT / "wrappers"}
LAYERS = ("config", "sim", "wrappers", "learning", "bridge", "cli")
TOP = ("gantry_sb3", "gantry_sb3.__main__")  # above every layer
LAYER_PACKAGES = {
    "gantry_sb3.config": "config",
    "gantry_sb3.presets": "config",  # the shipped config files
    "gantry_sb3.sim": "sim",
    "gantry_sb3.wrappers": "wrappers",
    "gantry_sb3.learning": "learning",
    "gantry_sb3.bridge": "bridge",
    "gantry_sb3.cli": "cli",
    # The module path zips saved before the learning/ layout name for MaskedDQN.
    "gantry_sb3.dqn": "learning",
}
_HTTP = ("fastapi", "starlette", "uvicorn", "httpx")  # the bridge's transport
FORBIDDEN = {  # third-party packages a layer must not import
    "config": ("gymnasium", "pettingzoo", "stable_baselines3", "sb3_contrib", "torch", *_HTTP),
    "sim": ("gymnasium", "pettingzoo", "stable_baselines3", "sb3_contrib", "torch", *_HTTP),
    "wrappers": ("stable_baselines3", "sb3_contrib", "torch", *_HTTP),
    "learning": _HTTP,
}


@dataclass(frozen=True)
class Import:
    source: str  # importing module
    target: str  # imported module of the package, or a third-party top-level package
    line: int
    internal: bool

    def where(self) -> str:
        return f"{self.source}:{self.line}"


def find_modules() -> dict[str, Path]:
    """Dotted module name -> file, for every module of the package."""
    modules = {}
    for package, folder in SOURCES.items():
        for path in sorted(folder.rglob("*.py")):
            parts = path.relative_to(folder).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            modules[".".join((package, *parts))] = path
    return modules


def _resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The longest prefix of ``name`` that is a module of the package."""
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        candidate = ".".join(parts[:k])
        if candidate in modules:
            return candidate
    return None


def imports_of(module: str, path: Path, modules: dict[str, Path]) -> Iterator[Import]:
    is_package = path.name == "__init__.py"
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the module's package upwards
                package = module.split(".") if is_package else module.split(".")[:-1]
                anchor = package[: len(package) - (node.level - 1)]
                base = ".".join([*anchor, *([base] if base else [])])
            if base == "__future__":
                continue
            # `from pkg import name` imports the submodule pkg.name if there is one.
            names = [
                f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names
            ]
        else:
            continue
        for name in dict.fromkeys(names):
            target = _resolve(name, modules)
            if target is not None:
                if target != module:
                    yield Import(module, target, node.lineno, internal=True)
            elif name.split(".")[0] != "gantry_sb3":
                yield Import(module, name.split(".")[0], node.lineno, internal=False)


def all_imports() -> tuple[dict[str, Path], list[Import]]:
    modules = find_modules()
    found = [imp for m, p in modules.items() for imp in imports_of(m, p, modules)]
    return modules, found


def layer_of(module: str) -> str | None:
    if module in TOP:
        return "top"
    owner = _resolve(module, {p: Path() for p in LAYER_PACKAGES})
    return LAYER_PACKAGES[owner] if owner is not None else None


def import_cycles(
    modules: dict[str, Path], found: list[Import]
) -> list[tuple[list[str], list[Import]]]:
    """Each group of modules that import each other (Tarjan's algorithm), with one of its
    cycles: the shortest way from its first module back to itself."""
    graph: dict[str, dict[str, Import]] = {m: {} for m in modules}
    for imp in found:
        if imp.internal:
            graph[imp.source].setdefault(imp.target, imp)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    groups: list[set[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = set()
            while True:
                w = stack.pop()
                group.add(w)
                if w == v:
                    break
            if len(group) > 1:
                groups.append(group)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    cycles = []
    for group in groups:
        start = min(group)
        paths = {start: list[Import]()}
        frontier = [start]
        while frontier and not any(start in graph[v] for v in frontier):
            nxt = []
            for v in frontier:
                for w, imp in sorted(graph[v].items()):
                    if w in group and w not in paths:
                        paths[w] = [*paths[v], imp]
                        nxt.append(w)
            frontier = nxt
        last = next(v for v in frontier if start in graph[v])
        cycles.append((sorted(group), [*paths[last], graph[last][start]]))
    return cycles


def upward_imports(found: list[Import]) -> list[str]:
    """Every import a module's layer does not allow, as ``module:line imports target``."""
    problems = []
    for imp in found:
        layer = layer_of(imp.source)
        if layer == "top":
            continue
        if imp.internal:
            target = layer_of(imp.target)
            if target == "top":
                problems.append(f"{imp.where()} imports the root package {imp.target}")
            elif target is not None and LAYERS.index(target) > LAYERS.index(layer or "cli"):
                problems.append(
                    f"{imp.where()} imports {imp.target}: {layer} must not import {target}"
                )
        elif imp.target in FORBIDDEN.get(layer or "", ()):
            problems.append(f"{imp.where()} imports {imp.target}: {layer} must not use it")
    return problems


def describe(group: list[str], cycle: list[Import]) -> str:
    path = " -> ".join(f"{imp.source} (line {imp.line})" for imp in cycle)
    return f"{', '.join(group)} import each other, e.g. {path} -> {cycle[0].source}"


# ---- the analysis itself, on small packages ------------------------------------------------
def _analyse(
    tmp_path: Path, files: dict[str, str], monkeypatch: pytest.MonkeyPatch
) -> tuple[dict[str, Path], list[tuple[list[str], list[Import]]], list[str]]:
    for name, text in files.items():
        path = tmp_path / "gantry_sb3" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    monkeypatch.setitem(SOURCES, "gantry_sb3", tmp_path / "gantry_sb3")
    monkeypatch.delitem(SOURCES, "gantry_sb3.wrappers")
    modules, found = all_imports()
    return modules, import_cycles(modules, found), upward_imports(found)


def test_the_analysis_finds_lazy_and_relative_cycles_and_upward_imports(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    modules, cycles, upward = _analyse(
        tmp_path,
        {
            "__init__.py": "",
            "cli/__init__.py": "from gantry_sb3.cli.app import main\n",
            "cli/app.py": "def main():\n    from . import plots\n",
            "cli/plots.py": "def f():\n    from gantry_sb3.cli.app import main\n",
            "sim/__init__.py": "",
            "sim/line.py": "import torch\nfrom gantry_sb3.learning import trainer\n",
            "learning/__init__.py": "",
            "learning/trainer.py": "from ..sim.line import x\n",
        },
        monkeypatch,
    )
    assert "gantry_sb3.cli.plots" in modules
    assert [group for group, _ in cycles] == [
        ["gantry_sb3.cli.app", "gantry_sb3.cli.plots"],
        ["gantry_sb3.learning.trainer", "gantry_sb3.sim.line"],
    ]
    assert upward == [
        "gantry_sb3.sim.line:1 imports torch: sim must not use it",
        "gantry_sb3.sim.line:2 imports gantry_sb3.learning.trainer: sim must not import learning",
    ]


# ---- the package -----------------------------------------------------------------------------
def test_every_module_belongs_to_a_layer() -> None:
    modules, _ = all_imports()
    assert [m for m in modules if layer_of(m) is None] == []


def test_no_import_cycles() -> None:
    modules, found = all_imports()
    cycles = [describe(*c) for c in import_cycles(modules, found)]
    assert not cycles, "\n".join(cycles)


@pytest.mark.parametrize("layer", LAYERS)
def test_layer_imports_only_downwards(layer: str) -> None:
    _, found = all_imports()
    upward = [p for p in upward_imports(found) if layer_of(p.split(":")[0]) == layer]
    assert not upward, "\n".join(upward)


if __name__ == "__main__":
    modules, found = all_imports()
    report = [f"cycle: {describe(*c)}" for c in import_cycles(modules, found)]
    report += [f"upward: {p}" for p in upward_imports(found)]
    report += [f"no layer: {m}" for m in modules if layer_of(m) is None]
    print("\n".join(report) or f"{len(modules)} modules: no cycles, every import downwards")
    sys.exit(1 if report else 0)
