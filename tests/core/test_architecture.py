"""The tree keeps its architecture: no import cycle anywhere in the package (late,
function-level imports included: a cycle hidden in a function is still a cycle), and
nothing under ``cloud_inverse/core`` imports Blender, so the core runs without it."""
from __future__ import annotations

import ast
from pathlib import Path

from conftest import REPO

PKG = REPO / "cloud_inverse"
BLENDER_MODULES = {"bpy", "bpy_extras", "mathutils", "addon_utils", "bl_ui", "bmesh", "gpu"}


def _modules() -> dict[str, tuple[Path, bool]]:
    """Dotted module name → (file, is_package) for every module of the package."""
    out = {}
    for f in PKG.rglob("*.py"):
        parts = list(f.relative_to(REPO).with_suffix("").parts)
        is_pkg = parts[-1] == "__init__"
        out[".".join(parts[:-1] if is_pkg else parts)] = (f, is_pkg)
    return out


def _imports(name: str, f: Path, is_pkg: bool, known: set[str]):
    """(imported module names within the package, top-level names of all imports) of one file."""
    inside, tops = set(), set()
    here = name.split(".") if is_pkg else name.split(".")[:-1]
    for node in ast.walk(ast.parse(f.read_text(), str(f))):
        if isinstance(node, ast.Import):
            for a in node.names:
                tops.add(a.name.split(".")[0])
                if a.name in known:
                    inside.add(a.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[: len(here) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
                tops.add(mod.split(".")[0])
            for a in node.names:
                sub = f"{mod}.{a.name}"
                if sub in known:
                    inside.add(sub)          # `from pkg import submodule`
                elif mod in known:
                    inside.add(mod)
    inside.discard(name)
    return inside, tops


def _graph():
    mods = _modules()
    known = set(mods)
    return mods, {m: _imports(m, f, p, known) for m, (f, p) in mods.items()}


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles():
    _, g = _graph()
    cycles = _cycles({m: inside for m, (inside, _) in g.items()})
    assert not cycles, f"import cycles: {cycles}"


def test_core_never_imports_blender():
    _, g = _graph()
    bad = {m: sorted(tops & BLENDER_MODULES) for m, (_, tops) in g.items()
           if m.startswith("cloud_inverse.core") and tops & BLENDER_MODULES}
    assert not bad, f"Blender imported under cloud_inverse/core: {bad}"


def test_core_never_imports_the_blender_side():
    _, g = _graph()
    bad = {m: sorted(i for i in inside if not i.startswith("cloud_inverse.core"))
           for m, (inside, _) in g.items() if m.startswith("cloud_inverse.core")}
    bad = {m: v for m, v in bad.items() if v}
    assert not bad, f"core imports outside core: {bad}"


def test_the_cycle_detector_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
