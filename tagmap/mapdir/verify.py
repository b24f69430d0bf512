"""``tagmap verify MAP``: every check of a map directory, in the order the command prints them
(docs/verify.md): the manifest, each listed file's size, sha256 and run hash, every loader (the
values), then the manifest's metric scale and geometry report as facts and warnings."""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from tagmap.errors import InputError
from tagmap.mapdir import artifacts
from tagmap.mapdir.integrity import listed_files, manifest_run_hash, parquet_run_hash, read_manifest, sha256_file
from tagmap.mapdir.workspace import MANIFEST_FILE


def verify_map(map_dir: str | os.PathLike) -> list[dict[str, Any]]:
    """Every check ``tagmap verify`` prints: ``{"check", "ok", "message"}`` per check, in order."""
    d = Path(map_dir)
    checks: list[dict[str, Any]] = []

    def add(name: str, ok: bool, message: str) -> None:
        checks.append({"check": name, "ok": bool(ok), "message": message})

    if not d.is_dir():
        add("map folder", False, f"{d}: not a folder")
        return checks
    try:
        manifest = read_manifest(d / MANIFEST_FILE)
    except InputError as exc:
        add("manifest.json", False, str(exc))
        manifest = None
    files = listed_files(manifest)
    run = manifest_run_hash(manifest)
    if manifest is None and not checks:
        add("manifest.json", False, f"{d / MANIFEST_FILE}: missing; the map's files cannot be checked")
    elif manifest is not None:
        if files is None:
            add("manifest.json", False, "lists no file hashes (an older tagmap or written by hand); rebuild the map")
        else:
            add("manifest.json", True, f"build {run}, {len(files)} files listed")
    for name, entry in sorted((files or {}).items()):
        p = d / name
        if not p.is_file():
            add(name, False, f"{p}: missing (the manifest lists it)")
            continue
        size = p.stat().st_size
        if size != entry.get("bytes"):
            add(name, False, f"{size} bytes, the manifest lists {entry.get('bytes')}")
            continue
        if sha256_file(p) != entry.get("sha256"):
            add(name, False, "sha256 differs from the manifest's")
            continue
        stamped = parquet_run_hash(p) if name.endswith(".parquet") else None
        if name.endswith(".parquet") and stamped != run:
            add(name, False, f"carries build {stamped}, the manifest build {run}")
            continue
        add(name, True, f"{size} bytes, sha256 {entry['sha256'][:12]}" + (f", build {stamped}" if stamped else ""))
    loaders: list[tuple[str, Callable[[], Any]]] = [
        ("load_map", lambda: artifacts.load_map(d)),
        ("proposals", lambda: artifacts.read_proposals(d / artifacts.PROPOSALS_FILE)),
        ("pose graph", lambda: artifacts.read_pose_graph(d)),
    ]
    for name, fn in loaders:
        if name == "proposals" and not (d / artifacts.PROPOSALS_FILE).exists():
            continue
        if name == "pose graph" and not (d / artifacts.POSE_GRAPH_NODES_FILE).exists():
            continue
        try:
            fn()
        except InputError as exc:
            add(name, False, str(exc))
        else:
            add(name, True, "loads, values valid")
    checks.extend(geometry_checks(manifest))
    return checks


def geometry_checks(manifest: Mapping[str, Any] | None) -> list[dict[str, Any]]:
    """The manifest's metric scale and geometry report as ``verify`` lines: facts and warnings
    (``"warning": true``), never failures (a build with a geometry error was never published)."""
    out: list[dict[str, Any]] = []
    if not manifest:
        return out
    metric = manifest.get("metric_scale")
    if isinstance(metric, Mapping):
        out.append({"check": "metric scale", "ok": True, "message": describe_metric_scale(metric)})
        warning = (metric.get("check") or {}).get("warning") if isinstance(metric.get("check"), Mapping) else None
        if warning:
            out.append({"check": "metric scale", "ok": True, "warning": True, "message": str(warning)})
    geometry = manifest.get("geometry")
    if isinstance(geometry, Mapping):
        out.append({"check": "geometry", "ok": True, "message": describe_geometry(geometry)})
        for w in geometry.get("warnings") or []:
            out.append({"check": "geometry", "ok": True, "warning": True, "message": str(w)})
    return out


def describe_metric_scale(metric: Mapping[str, Any]) -> str:
    """``0.1658 m per unit, prior (camera height), +/- 11 %``."""
    value, source = metric.get("value"), metric.get("source")
    cues = [str(c.get("cue")) for c in metric.get("cues") or [] if isinstance(c, Mapping)]
    unc = metric.get("uncertainty")
    text = f"{value:.4g} m per unit" if isinstance(value, (int, float)) else "unknown"
    text += f", {source}" + (f" ({', '.join(cues)})" if cues else "")
    return text + (f", +/- {100 * unc:.1f} %" if isinstance(unc, (int, float)) else "")


def describe_geometry(g: Mapping[str, Any]) -> str:
    """``25/25 frames posed, reprojection 0.62 px, 4.1 m across, cameras 1.41 m above the floor``."""
    parts = [f"{g.get('n_registered')}/{g.get('n_frames')} frames posed"]
    if g.get("median_reprojection_error_px") is not None:
        parts.append(f"reprojection {g['median_reprojection_error_px']:.2f} px")
    if g.get("focal_spread") is not None:
        parts.append(f"focal spread {g['focal_spread']:.2f}x")
    if g.get("scene_extent_m") is not None:
        parts.append(f"{g['scene_extent_m']:.1f} m across")
    if g.get("camera_to_floor_m") is not None:
        parts.append(f"cameras {g['camera_to_floor_m']:.2f} m above the floor")
    return ", ".join(parts)
