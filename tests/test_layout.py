"""The core's layout (issue 22, docs/architecture.md): no import cycle between any two modules
(a package and its own modules included, which the acyclic_siblings contract does not see;
imports under TYPE_CHECKING count), bench/ keeps at most 8 modules of its own, and no module
under bench/ exceeds 700 lines."""

from __future__ import annotations

from pathlib import Path

import grimp

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("bench", "drivers", "procedures", "reports", "sim_drivers")


def cycles(graph: grimp.ImportGraph) -> list[list[str]]:
    """The import graph's strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []
    for root in sorted(graph.modules):
        if root in index:
            continue
        work = [(root, iter(sorted(graph.find_modules_directly_imported_by(root))))]
        index[root] = low[root] = len(index)
        stack.append(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    work.append((child, iter(sorted(
                        graph.find_modules_directly_imported_by(child)))))
                elif child in stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    m = stack.pop()
                    component.append(m)
                    if m == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


def test_no_module_is_part_of_an_import_cycle() -> None:
    graph = grimp.build_graph(*PACKAGES, include_external_packages=False)
    assert cycles(graph) == []


def test_a_planted_cycle_is_found() -> None:
    graph = grimp.ImportGraph()
    for a, b in [("p", "p.a"), ("p.a", "p.b"), ("p.b", "p"), ("p.b", "p.c")]:
        graph.add_import(importer=a, imported=b)
    assert cycles(graph) == [["p", "p.a", "p.b"]]


def test_bench_keeps_few_modules_of_its_own_and_none_is_long() -> None:
    own = sorted(p.name for p in (REPO / "bench").glob("*.py"))
    assert len(own) <= 8, own
    long = {str(p.relative_to(REPO)): n for p in (REPO / "bench").rglob("*.py")
            if (n := len(p.read_text().splitlines())) > 700}
    assert long == {}


def test_no_test_module_imports_another() -> None:
    """What several test files share lives in tests/helpers/ (README, *Testing*): importing a
    test module would run its module-level code and drag its fixtures along."""
    test_modules = {p.stem for p in (REPO / "tests").rglob("test_*.py")}
    found = []
    for path in (REPO / "tests").rglob("*.py"):
        for n, line in enumerate(path.read_text().splitlines(), 1):
            words = line.split()
            if len(words) >= 2 and words[0] in ("from", "import") and \
                    words[1].split(".")[-1] in test_modules:
                found.append(f"{path.relative_to(REPO)}:{n}: {line.strip()}")
    assert found == []
