"""The import graph: no cycles, and imports flow one way (common at the bottom; the drone's code never
imports the simulator or the ground station; what flies never imports training, data or evaluation).

Every import counts, including those inside functions, which is where cycles used to hide.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("common", "onboard", "groundstation", "sim")

# package (or subpackage) -> the project packages it must never import
FORBIDDEN: dict[str, tuple[str, ...]] = {
    "common": ("onboard", "groundstation", "sim"),
    "onboard": ("groundstation", "sim"),
    "sim": ("groundstation", "onboard"),
    "groundstation.models": (
        "groundstation.flight",
        "groundstation.training",
        "groundstation.datagen",
        "groundstation.evaluation",
        "onboard",
        "sim",
    ),
    "groundstation.flight": (
        "groundstation.training",
        "groundstation.datagen",
        "groundstation.evaluation",
        "onboard",
        "sim",
    ),
    "groundstation.datagen": ("groundstation.training", "groundstation.evaluation"),
    "groundstation.training": ("groundstation.evaluation",),
}

# the only module allowed to import each third-party library (one adapter per middleware or hardware library)
ADAPTERS: dict[str, set[str]] = {
    "zenoh": {"common.transport"},
    "pyrealsense2": {"common.realsense"},
    "rosbags": {"common.rosbags_io"},
    "mavsdk": {"onboard.mavsdk_link"},
    "pymavlink": {"sim.autopilot.link"},
    "open3d": {"sim.open3d_scene"},
    "ompl": {"groundstation.datagen.ompl_planners"},
    "rerun": {"groundstation.flight.viewer"},
    "openvino": {"groundstation.models.openvino_runtime"},
    "onnx": {"groundstation.models.openvino_runtime"},
    "cryptography": {"common.keys"},
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """Every module name this file imports, resolved to project modules where it names one."""
    tree = ast.parse(path.read_text(), str(path))
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            out.update(f"{node.module}.{alias.name}" for alias in node.names)  # `from pkg import module`
    return out


def _graph() -> dict[str, set[str]]:
    files = {_module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}
    graph = {}
    for name, path in files.items():
        graph[name] = {m for m in _imports(path) if m in files and m != name}
    return graph


def _third_party(path: Path) -> set[str]:
    return {m.split(".")[0] for m in _imports(path)}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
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


def _within(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def test_no_import_cycles() -> None:
    # a package's __init__ importing its own submodules is not a cycle worth naming
    graph = {m: {d for d in deps if not _within(m, d)} for m, deps in _graph().items()}
    assert _cycles(graph) == []


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_imports_flow_one_way(package: str) -> None:
    bad = sorted(
        f"{m} -> {d}"
        for m, deps in _graph().items()
        if _within(m, package)
        for d in deps
        for f in FORBIDDEN[package]
        if _within(d, f)
    )
    assert bad == []


@pytest.mark.parametrize("library", sorted(ADAPTERS))
def test_one_adapter_per_library(library: str) -> None:
    files = {_module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}
    importers = {m for m, p in files.items() if library in _third_party(p)}
    assert importers == ADAPTERS[library]


def test_the_checker_sees_function_level_imports(tmp_path: Path) -> None:
    f = tmp_path / "m.py"
    f.write_text("def f():\n    from groundstation.flight import planner\n")
    assert "groundstation.flight.planner" in _imports(f)
    assert _cycles({"a": {"b"}, "b": {"a"}, "c": set()}) == [["a", "b"]]
