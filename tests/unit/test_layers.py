"""The package's import graph: the layer contract (``lint-imports``, pyproject's [tool.importlinter])
and no cycle at all, a package's ``__init__`` and its own modules included (import-linter's
``acyclic_siblings`` checks siblings only)."""

from __future__ import annotations

import pytest

grimp = pytest.importorskip("grimp")


def _cycles(graph) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]
    for root in sorted(graph.modules):
        if root in index:
            continue
        work = [(root, iter(sorted(graph.find_modules_directly_imported_by(root))))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        x = stack.pop()
                        on.discard(x)
                        comp.append(x)
                        if x == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
            elif w not in index:
                index[w] = low[w] = counter[0]
                counter[0] += 1
                stack.append(w)
                on.add(w)
                work.append((w, iter(sorted(graph.find_modules_directly_imported_by(w)))))
            elif w in on:
                low[v] = min(low[v], index[w])
    return out


def test_no_module_of_the_package_imports_itself_back_through_a_cycle():
    # No cache: a .grimp_cache written into the tree would race the tour test's "nothing written" check.
    assert _cycles(grimp.build_graph("plasticity_backdoor", cache_dir=None)) == []


def test_the_cycle_finder_finds_a_hand_made_cycle():
    g = grimp.ImportGraph()
    for m in ("p", "p.a", "p.b", "p.c"):
        g.add_module(m)
    g.add_import(importer="p.a", imported="p.b")
    g.add_import(importer="p.b", imported="p")
    g.add_import(importer="p", imported="p.a")
    g.add_import(importer="p.c", imported="p.a")
    assert _cycles(g) == [["p", "p.a", "p.b"]]


def test_the_layer_contract_holds():
    from importlinter.cli import lint_imports

    # no cache either: an .import_linter_cache written meanwhile fails the tour's "nothing written" check
    assert lint_imports(no_cache=True) == 0
