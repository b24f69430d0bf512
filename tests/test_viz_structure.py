"""tagmap.viz has no import cycle (issue 19: export <-> gltf): what the PLY/Rerun and GLB writers
share, the export's content and colours, lives in tagmap.viz.content."""

from __future__ import annotations

from test_import_structure import REPO, cycles, import_graph


def test_viz_has_no_import_cycle():
    edges, _ = import_graph(REPO / "tagmap" / "viz", "tagmap.viz")
    assert cycles(edges) == []
    assert "tagmap.viz.export" not in edges["tagmap.viz.gltf"] and "tagmap.viz.content" in edges["tagmap.viz.gltf"]
