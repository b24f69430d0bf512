"""`tagmap info MAP_DIR`: counts, bytes on disk and bytes in memory of a map directory, and its
metric scale, world up and geometry report (with their warnings) when the manifest has them."""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    from tagmap.cli._options import add_command

    p = add_command(
        subparsers,
        "info",
        help="counts, bytes on disk and in memory of a map",
        description=__doc__,
        epilog="examples:\n  tagmap info demo_out/map\n  tagmap info demo_out/map --json",
    )
    p.add_argument("map_dir", metavar="MAP_DIR", help="map directory")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def summarize(map_dir: str | Path) -> dict:
    """Everything `tagmap info` prints, as a JSON-serialisable dict."""
    import pyarrow.parquet as pq

    from tagmap.files import local_path
    from tagmap.mapdir import artifacts

    d = Path(map_dir)
    tm = artifacts.load_map(d)
    vt = tm.viewpoints
    reasons = Counter(str(r).split(":")[0] for r, k in zip(vt.filter_reason, vt.kept) if not k)
    counts = {
        "viewpoints": len(vt),
        "viewpoints_kept": int(vt.kept.sum()),
        "viewpoints_dropped": int((~vt.kept).sum()),
        "unique_tags": len(tm),
        "tags_with_kept_viewpoints": len(tm.tag_counts()),
        "tag_viewpoint_pairs": tm.n_pairs,
    }
    if (d / artifacts.PROPOSALS_FILE).exists():
        props = artifacts.read_proposals(d / artifacts.PROPOSALS_FILE)
        counts["proposals"] = props.num_rows
        counts["tags_with_proposals"] = len(set(props.column("tag").to_pylist()))
    if (d / artifacts.POSE_GRAPH_NODES_FILE).exists():
        counts["pose_graph_nodes"] = pq.read_metadata(local_path(d / artifacts.POSE_GRAPH_NODES_FILE)).num_rows
    if (d / artifacts.POSE_GRAPH_EDGES_FILE).exists():
        counts["pose_graph_edges"] = pq.read_metadata(local_path(d / artifacts.POSE_GRAPH_EDGES_FILE)).num_rows
    names = (
        artifacts.VIEWPOINTS_FILE,
        artifacts.TAGS_FILE,
        artifacts.PROPOSALS_FILE,
        artifacts.POSE_GRAPH_NODES_FILE,
        artifacts.POSE_GRAPH_EDGES_FILE,
        artifacts.MANIFEST_FILE,
        artifacts.MESH_FILE,
    )
    disk = artifacts.disk_bytes(d, names)
    tag_map_disk = sum(disk.get(n, 0) for n in (artifacts.VIEWPOINTS_FILE, artifacts.TAGS_FILE))
    memory = tm.nbytes()
    manifest = artifacts.read_manifest(d / artifacts.MANIFEST_FILE) or {}
    return {
        "map_dir": str(d),
        "counts": counts,
        "dropped_reasons": dict(reasons),
        "bytes_on_disk": disk,
        "tag_map_bytes_on_disk": tag_map_disk,
        "bytes_in_memory": memory,
        "bytes_per_viewpoint": {"disk": tag_map_disk / max(1, len(vt)), "memory": memory["total"] / max(1, len(vt))},
        "tagger": tagger.get("id") if isinstance(tagger := manifest.get("tagger"), dict) else None,
        "created_utc": manifest.get("created_utc") if isinstance(manifest.get("created_utc"), str) else None,
        "metric_scale": manifest.get("metric_scale") if isinstance(manifest.get("metric_scale"), dict) else None,
        "world_up": (
            conventions.get("world_up") if isinstance(conventions := manifest.get("conventions"), dict) else None
        ),
        "geometry": manifest.get("geometry") if isinstance(manifest.get("geometry"), dict) else None,
    }


def _human(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if abs(n) < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n} B"


def run(args: argparse.Namespace) -> int:
    s = summarize(args.map_dir)
    if args.json:
        print(json.dumps(s, indent=2))
        return 0
    print(f"map {s['map_dir']}" + (f"  (tagger {s['tagger']})" if s["tagger"] else ""))
    for k, v in s["counts"].items():
        print(f"  {k:<28} {v}")
    for k, v in s["dropped_reasons"].items():
        print(f"    dropped: {k:<18} {v}")
    print("bytes on disk")
    for k, v in s["bytes_on_disk"].items():
        print(f"  {k:<28} {v:>12,}  {_human(v)}")
    print("bytes in memory (tag map)")
    for k, v in s["bytes_in_memory"].items():
        print(f"  {k:<28} {v:>12,}  {_human(v)}")
    b = s["bytes_per_viewpoint"]
    print(f"per viewpoint: {b['disk']:.1f} B on disk, {b['memory']:.1f} B in memory")
    _print_geometry(s)
    return 0


def _print_geometry(s: dict) -> None:
    """The metric scale, world up and geometry report of the manifest (maps built before have none)."""
    from tagmap.mapdir.verify import describe_geometry, describe_metric_scale

    metric, geometry, up = s.get("metric_scale"), s.get("geometry"), s.get("world_up")
    if isinstance(metric, dict):
        print(f"metric scale: {describe_metric_scale(metric)}")
        warning = (metric.get("check") or {}).get("warning") if isinstance(metric.get("check"), dict) else None
        if warning:
            print(f"  warning: {warning}")
    if isinstance(up, dict) and up.get("vector"):
        print(f"world up: {', '.join(f'{v:.3f}' for v in up['vector'])} ({up.get('source')})")
    if isinstance(geometry, dict):
        print(f"geometry: {describe_geometry(geometry)}")
        for w in geometry.get("warnings") or []:
            print(f"  warning: {w}")
