"""The package's import graph: every import statement between toatrack's files (lazy ones
inside functions and `if TYPE_CHECKING:` ones included: a type is a dependency too), the
edges that run up the declared layers, and the circles.

    python scripts/import_graph.py            # counts, back-edges, circles
    python scripts/import_graph.py --edges    # every edge too

tests/test_import_layers.py asserts on the same graph (no circle, nothing importing above
its layer, no service importing the CLI), so the layer table below is the one of record.
"""

from __future__ import annotations

import argparse
import ast
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "src" / "toatrack"

# Layer of each module (a module name or a package prefix; the longest prefix wins). A
# module may import its own layer and the layers below, never above (design.md §8: the
# vocabulary at the bottom; measurement and noise models above it; estimators above those;
# simulator, services, runner and CLI on top). Within a layer any edge is allowed as long
# as it makes no circle.
LAYERS: dict[str, int] = {
    # 0: the vocabulary: ids, messages, the scenario's data
    "toatrack": 0,  # the package's __init__ (the version)
    "toatrack.model": 0,
    "toatrack.messages": 0,
    "toatrack.scenario": 0,
    "toatrack.estimator_registry": 0,  # which estimators exist (they register themselves)
    "toatrack.speed": 0,
    "toatrack.flights": 0,  # a recorded flight's data (pairs, anchors, truth)
    "toatrack.eventlog": 0,
    "toatrack.pair_messages": 0,
    # 1: the physics: noise models, measurement draws, trajectories, kinematics
    "toatrack.noise_models": 1,
    "toatrack.noise_info": 1,
    "toatrack.measurement": 1,
    "toatrack.trajectories": 1,
    "toatrack.world": 1,
    "toatrack.reachability": 1,
    "toatrack.tuning": 1,
    # 2: estimation: the estimators, the bound, the scorer's metrics, navigation
    "toatrack.estimators": 2,
    "toatrack.pcrb": 2,
    "toatrack.metrics": 2,
    "toatrack.navigation": 2,
    "toatrack.multi": 2,
    "toatrack.scenes": 2,
    "toatrack.flightlog": 2,
    # 3: running it: the closed loop, scoring, figures, recordings, the wire
    "toatrack.simulator": 3,
    "toatrack.scoring": 3,
    "toatrack.plots": 3,
    "toatrack.recording": 3,
    "toatrack.transport": 3,
    "toatrack.identity": 3,  # a participant's files in a secure directory (the wire reads)
    "toatrack.schemas": 3,
    # a recorded flight run offline (simulate's analogue), scored, recorded; its fusion core
    "toatrack.flight_cli": 3,
    "toatrack.flight_score": 3,
    "toatrack.flight_recording": 3,
    "toatrack.pair_fusion": 3,
    # 4: the services (each imports only what it runs: tests/test_service_imports.py), and
    # the key material of a run, made from their node table (services.topology)
    "toatrack.services": 4,
    "toatrack.security": 4,
    # 5: the runner and its console
    "toatrack.launch": 5,
    "toatrack.console": 5,
    "toatrack.catalog": 5,  # `toatrack runs` / `show`: the runs launch wrote, on its console
    # 6: the command line
    "toatrack.cli": 6,
    "toatrack.__main__": 6,
}

CLI = "toatrack.cli"


@dataclass(frozen=True)
class Edge:
    source: str  # importing module
    target: str  # imported module
    line: int
    lazy: bool  # inside a function (runs when called, not on import)
    typing: bool = False  # under `if TYPE_CHECKING:` (never runs)


def module_name(path: Path, root: Path = ROOT) -> str:
    rel = path.relative_to(root.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules(root: Path) -> dict[str, Path]:
    return {module_name(p, root): p for p in sorted(root.rglob("*.py"))}


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING")


_Found = tuple[ast.Import | ast.ImportFrom, bool, bool]


def _imports(tree: ast.AST) -> Iterator[_Found]:
    """Every import statement, with whether it sits inside a function and whether under
    `if TYPE_CHECKING:`."""

    def walk(node: ast.AST, lazy: bool, typing: bool) -> Iterator[_Found]:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _is_type_checking(child):
                for sub in child.body:
                    yield from walk_one(sub, lazy, True)
                for sub in child.orelse:
                    yield from walk_one(sub, lazy, typing)
                continue
            yield from walk_one(child, lazy, typing)

    def walk_one(child: ast.AST, lazy: bool, typing: bool) -> Iterator[_Found]:
        if isinstance(child, ast.Import | ast.ImportFrom):
            yield child, lazy, typing
        inner = lazy or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda)
        yield from walk(child, inner, typing)

    yield from walk(tree, False, False)


def _resolve(name: str, known: dict[str, Path]) -> str | None:
    """The longest known module that `name` (a dotted path) names or lies in."""
    parts = name.split(".")
    while parts:
        candidate = ".".join(parts)
        if candidate in known:
            return candidate
        parts.pop()
    return None


def edges(root: Path = ROOT) -> list[Edge]:
    """Every import between two files of the package (one per statement and target)."""
    known = _modules(root)
    out: list[Edge] = []
    for mod, path in known.items():
        is_pkg = path.name == "__init__.py"
        tree = ast.parse(path.read_text(), str(path))
        for node, lazy, typing in _imports(tree):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                if node.level:
                    base = mod.split(".")
                    drop = node.level - (1 if is_pkg else 0)
                    base = base[: len(base) - drop] if drop else base
                    prefix = ".".join(base)
                    full = f"{prefix}.{node.module}" if node.module else prefix
                else:
                    full = node.module or ""
                # `from pkg import sub` imports the submodule when there is one
                subs = [f"{full}.{a.name}" for a in node.names]
                targets = [s if s in known else full for s in subs]
            seen: set[str] = set()
            for t in targets:
                hit = _resolve(t, known) if t.startswith("toatrack") else None
                if hit is None or hit == mod or hit in seen:
                    continue
                seen.add(hit)
                out.append(Edge(mod, hit, node.lineno, lazy, typing))
    return out


def layer(mod: str) -> int | None:
    parts = mod.split(".")
    while parts:
        key = ".".join(parts)
        if key in LAYERS:
            return LAYERS[key]
        parts.pop()
    return None


def back_edges(es: list[Edge]) -> list[Edge]:
    """Edges from a lower layer to a higher one."""
    out = []
    for e in es:
        a, b = layer(e.source), layer(e.target)
        if a is not None and b is not None and b > a:
            out.append(e)
    return out


def unlayered(root: Path = ROOT) -> list[str]:
    return [m for m in _modules(root) if layer(m) is None]


def circles(es: list[Edge]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    graph: dict[str, set[str]] = {}
    for e in es:
        graph.setdefault(e.source, set()).add(e.target)
        graph.setdefault(e.target, set())
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]
    sys.setrecursionlimit(max(10000, sys.getrecursionlimit()))

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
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

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def cli_importers(es: list[Edge]) -> list[Edge]:
    return [e for e in es if e.target == CLI and e.source.startswith("toatrack.services")]


def _how(e: Edge) -> str:
    return ", lazy" * e.lazy + ", types only" * e.typing


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--edges", action="store_true", help="print every edge")
    ap.add_argument("--root", type=Path, default=ROOT, help="the package's directory")
    args = ap.parse_args(argv)
    es = edges(args.root)
    pairs = {(e.source, e.target) for e in es}
    back = back_edges(es)
    circ = circles(es)
    print(f"imports between files: {len(es)} statements-targets, {len(pairs)} distinct "
          f"pairs ({sum(e.lazy for e in es)} lazy, {sum(e.typing for e in es)} for types only)")
    print(f"back-edges (up the layers): {len(back)}")
    for e in back:
        print(f"  {e.source} -> {e.target} (line {e.line}{_how(e)})")
    print(f"circles: {len(circ)}")
    for c in circ:
        print(f"  {' <-> '.join(c)}")
    print(f"services importing the CLI: {len(cli_importers(es))}")
    for e in cli_importers(es):
        print(f"  {e.source} -> {e.target} (line {e.line})")
    missing = unlayered(args.root)
    if missing:
        print(f"modules without a layer: {', '.join(missing)}")
    if args.edges:
        for e in sorted(es, key=lambda e: (e.source, e.target)):
            print(f"{e.source} -> {e.target}{_how(e)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
