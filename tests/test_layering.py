"""The import graph of our packages: who may import whom, and no cycles (issue 12).

``lifcore`` imports nothing of ours; ``sim_link``, ``edge``, ``gcs`` and ``export`` stand on
``lifcore`` alone (``export`` may also import ``edge``, whose model files it writes); only
``lif``, the command line, combines them. Every import counts, at module level or inside a
function (a lazy import is still a dependency). A module-level cycle would make the order of
imports matter, so none is allowed either.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("lifcore", "sim_link", "edge", "gcs", "export", "lif")
ALLOWED = {
    "lifcore": set(),
    "sim_link": {"lifcore"},
    "edge": {"lifcore"},
    "gcs": {"lifcore"},
    "export": {"lifcore", "edge"},
    "lif": {"lifcore", "sim_link", "edge", "gcs", "export"},
}


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def our_imports(path: Path, me: str | None = None) -> list[tuple[str, int]]:
    """(imported module, line) for every import of one of our packages in a file (module ``me``)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    me = me or module_name(path)
    out = []
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against this module's package
                base = me.split(".")[: len(me.split(".")) - node.level + (path.name == "__init__.py")]
                names = [".".join(base + ([node.module] if node.module else []))]
            elif node.module:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        out += [(n, node.lineno) for n in names if n.split(".")[0] in PACKAGES]
    return out


def modules() -> dict[str, Path]:
    return {module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}


def layering_violations(mods: dict[str, Path]) -> list[str]:
    bad = []
    for mod, path in sorted(mods.items()):
        pkg = mod.split(".")[0]
        for target, line in our_imports(path, mod):
            other = target.split(".")[0]
            if other != pkg and other not in ALLOWED[pkg]:
                bad.append(f"{path}:{line} ({pkg}) imports {target}")
    return bad


def test_every_package_imports_only_the_packages_below_it():
    bad = layering_violations(modules())
    assert not bad, "imports against the layering:\n" + "\n".join(bad)


def test_lifcore_needs_nothing_but_numpy_at_import():
    """The shared core stays numpy-only: any other third-party import is inside a function."""
    bad = []
    for mod, path in modules().items():
        if not mod.startswith("lifcore"):
            continue
        for node in ast.parse(path.read_text(encoding="utf-8")).body:
            if isinstance(node, (ast.Import, ast.ImportFrom)) and not getattr(node, "level", 0):
                for name in [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]:
                    top = name.split(".")[0]
                    if top not in ("numpy", "lifcore", "__future__") and not _stdlib(top):
                        bad.append(f"{path.relative_to(ROOT)}:{node.lineno} imports {name} at module level")
    assert not bad, "\n".join(bad)


def _stdlib(top: str) -> bool:
    import sys

    return top in sys.stdlib_module_names


def test_no_module_imports_itself_round_a_cycle():
    mods = modules()
    graph = {m: set() for m in mods}
    for mod, path in mods.items():
        for target, _ in our_imports(path):
            # "from a.b import c" names a.b.c: keep the longest prefix that is a module
            while target and target not in mods:
                target = target.rpartition(".")[0]
            if target and target != mod and not mod.startswith(target + "."):
                graph[mod].add(target)
    # Tarjan's strongly connected components (iterative): any component of 2+ modules is a cycle
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    cycles = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        cycles.append(sorted(comp))
    assert not cycles, "import cycles: " + "; ".join(" <-> ".join(c) for c in cycles)


def test_the_checker_sees_a_lazy_forbidden_import_and_allows_a_permitted_one(tmp_path):
    """The rule is not vacuous: a function-level sim_link import in an edge module is reported."""
    bad_f, ok_f = tmp_path / "probe.py", tmp_path / "fine.py"
    bad_f.write_text("def f():\n    from sim_link.synth import stream_samples\n    return stream_samples\n")
    ok_f.write_text("from edge.node import EdgeNode\nimport lifcore.boxes\n")
    assert layering_violations({"edge.probe": bad_f, "export.fine": ok_f}) == [
        f"{bad_f}:2 (edge) imports sim_link.synth", f"{bad_f}:2 (edge) imports sim_link.synth.stream_samples"]
