"""No import cycle inside the package: every import statement counts, module level or inside a
function (grimp, the graph import-linter checks its layer contract on, reads both)."""

from __future__ import annotations

import grimp


def _cycles(adj: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for root in sorted(adj):
        if root in index:
            continue
        work = [(root, iter(sorted(adj[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(adj[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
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
    return found


def test_cycle_finder_sees_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle_in_epidiff():
    graph = grimp.build_graph("epidiff", include_external_packages=False)
    adj = {m: set(graph.find_modules_directly_imported_by(m)) for m in graph.modules}
    assert _cycles(adj) == []


def _package(module: str, siblings: list[str]) -> str | None:
    """The sibling package ``module`` belongs to (the longest matching name), if any."""
    hits = [s for s in siblings if module == s or module.startswith(s + ".")]
    return max(hits, key=len) if hits else None


def test_no_two_siblings_of_a_layer_import_each_other():
    """Packages that share a layer of the import-linter contract import at most one way."""
    import tomllib
    from pathlib import Path

    pyproject = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())
    (contract,) = [c for c in pyproject["tool"]["importlinter"]["contracts"] if c["type"] == "layers"]
    graph = grimp.build_graph("epidiff", include_external_packages=False)
    both = []
    for layer in contract["layers"]:
        siblings = [s.strip() for s in layer.split(":")]
        edges = set()
        for m in graph.modules:
            a = _package(m, siblings)
            for imported in graph.find_modules_directly_imported_by(m) if a else ():
                b = _package(imported, siblings)
                if b and b != a:
                    edges.add((a, b))
        both += sorted((a, b) for a, b in edges if (b, a) in edges and a < b)
    assert both == [], f"siblings importing each other: {both}"
