"""The package's import graph (scripts/import_graph.py): no circle between its files, no
service importing the CLI, every module in the layer table, and no edge up the layers
beyond the few listed below (the list may only shrink)."""

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("import_graph", ROOT / "scripts" /
                                              "import_graph.py")
assert spec is not None and spec.loader is not None
import_graph = importlib.util.module_from_spec(spec)
sys.modules["import_graph"] = import_graph  # dataclasses look their module up
spec.loader.exec_module(import_graph)

# Edges up the layers still there, (importer, imported): each a known debt, not a licence.
KNOWN_BACK_EDGES = {
    ("toatrack.scenario.sections", "toatrack.noise_models"),  # [noise.uwb] is noise_models.UwbNoise
}


def test_the_graph_is_read():
    es = import_graph.edges()
    pairs = {(e.source, e.target) for e in es}
    # a few edges every version has: a top-level, a lazy and a types-only one
    assert ("toatrack.estimators.kalman", "toatrack.estimators.base") in pairs
    assert any(e.lazy for e in es) and any(e.typing for e in es)
    assert len(pairs) > 200


def test_no_circle():
    circles = import_graph.circles(import_graph.edges())
    assert circles == [], "\n".join(" <-> ".join(c) for c in circles)


def test_circles_are_found(tmp_path):
    # the check itself: a two-module circle made of a lazy and a types-only import
    pkg = tmp_path / "toatrack"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("def f():\n    from . import b\n")
    (pkg / "b.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                              "    from .a import f\n")
    (pkg / "c.py").write_text("from . import a\n")
    es = import_graph.edges(pkg)
    assert import_graph.circles(es) == [["toatrack.a", "toatrack.b"]]


def test_no_new_edge_up_the_layers():
    back = {(e.source, e.target) for e in import_graph.back_edges(import_graph.edges())}
    assert back <= KNOWN_BACK_EDGES, sorted(back - KNOWN_BACK_EDGES)


def test_no_service_imports_the_cli():
    assert import_graph.cli_importers(import_graph.edges()) == []
