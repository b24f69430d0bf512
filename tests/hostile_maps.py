"""Hostile map directories written with pyarrow alone, as another tool (or an attacker) would:
tag names holding markup, maths, control characters, bidi overrides and newlines, malformed
manifests, named pipes where files belong. Answers are known by hand: eight cameras on a ring
around the origin, every tag seen by the same five of them, one proposal per tag."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

HOSTILE_TAGS = [
    "<!-- not a comment",
    "</script><script>document.title='pwned'</script>",
    "<a href='https://evil.example/'>click</a>",
    "<span style='font-size:200px'>big</span>",
    "$x^$ breaks $\\frac{1}{0}$",
    "price $5",
    "dining\nroom",
    "red\x1b[31mchair\x1b[0m",
    "\x1b]0;window title\x07bell",
    "safe\rOVERWRITTEN",
    "rtl\u202eevil\u202c",
    "iso\u2066late",
    "tab\tin name",
    "  padded  ",
    "back\\slash",
    '"quoted"',
    "hash#1",
    "caf\u00e9 \U0001fa91",
    "x" * 300,
    "plain chair",
]
N_VIEWS = 8


def ring_poses(n: int = N_VIEWS, radius_m: float = 2.0) -> np.ndarray:
    """Cameras on a ring 1.5 m up, each looking at the origin (camera-to-world, OpenCV axes)."""
    poses = []
    for k in range(n):
        a = 2 * np.pi * k / n
        c = np.array([radius_m * np.cos(a), radius_m * np.sin(a), 1.5])
        z = -c / np.linalg.norm(c)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, c
        poses.append(T)
    return np.stack(poses)


def write_foreign_map(
    d: Path,
    tags: list[str] = HOSTILE_TAGS,
    proposals: bool = True,
    view_ids: list[str] | None = None,
    manifest: object = None,
) -> Path:
    """A map as another tool writes it: plain Parquet (no tagmap metadata), no manifest unless
    ``manifest`` is given (written as JSON, or as raw text when it is a string)."""
    d.mkdir(parents=True, exist_ok=True)
    ids = view_ids or [f"v{i}" for i in range(N_VIEWS)]
    T = ring_poses(len(ids))
    n = len(ids)
    vp = pa.table(
        {
            "viewpoint_id": pa.array(ids, pa.string()),
            "T_world_cam": pa.FixedSizeListArray.from_arrays(pa.array(T.reshape(-1)), 16),
            "fx": pa.array(np.full(n, 200.0)),
            "fy": pa.array(np.full(n, 200.0)),
            "cx": pa.array(np.full(n, 160.0)),
            "cy": pa.array(np.full(n, 120.0)),
            "width": pa.array(np.full(n, 320, np.int32)),
            "height": pa.array(np.full(n, 240, np.int32)),
            "far_m": pa.array(np.full(n, 4.0, np.float32)),
        }
    )
    pq.write_table(vp, d / "viewpoints.parquet")
    rows_tag, rows_vid = [], []
    for t in tags:
        for i in range(5):
            rows_tag.append(t)
            rows_vid.append(ids[i % n])
    pq.write_table(
        pa.table({"tag": pa.array(rows_tag, pa.string()), "viewpoint_id": pa.array(rows_vid, pa.string())}),
        d / "tags.parquet",
    )
    if proposals:
        cols: dict[str, list] = {k: [] for k in ("tag", "proposal_id", "votes", "level", "n_voxels")}
        box = {k: [] for k in ("xmin", "ymin", "zmin", "xmax", "ymax", "zmax")}
        for k, t in enumerate(tags):
            cols["tag"].append(t)
            cols["proposal_id"].append(f"{t}#0")
            cols["votes"].append(5 + k % 3)
            cols["level"].append(0.5)
            cols["n_voxels"].append(10)
            x = -1.0 + 0.1 * (k % 20)
            for c, v in zip(box, (x, -0.3, 0.0, x + 0.2, 0.3, 0.8)):
                box[c].append(v)
        table = pa.table(
            {
                **{k: pa.array(v) for k, v in cols.items() if k not in ("votes", "n_voxels", "level")},
                "votes": pa.array(cols["votes"], pa.int32()),
                "level": pa.array(cols["level"], pa.float32()),
                "n_voxels": pa.array(cols["n_voxels"], pa.int32()),
                **{k: pa.array(v, pa.float64()) for k, v in box.items()},
            }
        )
        pq.write_table(table, d / "proposals.parquet")
    if manifest is not None:
        text = manifest if isinstance(manifest, str) else json.dumps(manifest)
        (d / "manifest.json").write_text(text)
    return d


def make_fifo(path: Path) -> Path:
    """Replace ``path`` by a named pipe that nobody writes (opening it to read would wait for ever)."""
    if path.exists():
        path.unlink()
    os.mkfifo(path)
    return path


CONTROL = [chr(c) for c in range(32) if chr(c) not in "\n\t"] + ["\x7f", "\x85", "\x9b", "\u202e", "\u2066"]


def terminal_clean(text: str) -> bool:
    """No control character but newline and tab (what tagmap may write to a terminal)."""
    return not any(c in text for c in CONTROL)
