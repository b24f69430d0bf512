"""Helpers shared by the pipeline tests: small scenes built in tmp folders and Luigi runners."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LUIGI = str(Path(sys.executable).with_name("luigi"))


def sevenscenes_subset(src: Path, dst: Path, every: int = 10, count: int = 20) -> Path:
    """A 7-Scenes-style folder in a tmp dir with ``count`` frames (every ``every``-th) of ``src``.

    Tests must not edit shared data, and bad-input tests corrupt files, so they work on a copy
    in their own tmp folder (never inside the repository).
    """
    dst.mkdir(parents=True, exist_ok=True)
    frames = sorted((src / "frames").glob("frame-*.color.jpg"))[::every][:count]
    (dst / "frames").mkdir(exist_ok=True)
    for color in frames:
        stem = color.name.split(".color.")[0]
        for suffix in (".color.jpg", ".depth.png", ".pose.txt"):
            shutil.copyfile(src / "frames" / f"{stem}{suffix}", dst / "frames" / f"{stem}{suffix}")
    for name in ("camera-intrinsics.txt", "gravity-direction.txt"):
        if (src / name).exists():
            shutil.copyfile(src / name, dst / name)
    return dst


def procedural_scene(
    dst: Path, seed: int = 1, n_rooms: int = 2, n_frames: int = 10, width: int = 160, height: int = 120
) -> Path:
    """A small label-carrying procedural apartment (the project's own generator)."""
    from tagmap.scenes.procedural import generate_scene

    return generate_scene(
        dst, seed=seed, n_rooms=n_rooms, n_frames=n_frames, width=width, height=height, progress=False
    )


def run_luigi(
    args: list[str], cwd: Path | None = None, timeout: float = 600, env: dict | None = None, **popen
) -> subprocess.CompletedProcess:
    """Run the ``luigi`` CLI of this venv (``--module pipeline`` prepended)."""
    full_env = {**os.environ, "OMP_NUM_THREADS": "1", **(env or {})}
    return subprocess.run(
        [LUIGI, "--module", "pipeline", *args],
        cwd=cwd or REPO,
        env=full_env,
        capture_output=True,
        text=True,
        timeout=timeout,
        **popen,
    )


def stages_run(out_dir: Path) -> list[str]:
    """Stages that started, in order, from OUT/build-log.jsonl."""
    from tagmap.mapdir.workspace import read_build_log

    return [e["stage"] for e in read_build_log(out_dir) if e["event"] == "start"]


def final_artifacts(out_dir: Path) -> dict[str, object]:
    """The final artifacts of a map directory as pandas frames (for comparisons)."""
    import pyarrow.parquet as pq

    names = ("viewpoints", "tags", "proposals", "pose_graph_nodes", "pose_graph_edges")
    return {n: pq.read_table(out_dir / f"{n}.parquet").to_pandas() for n in names}


def assert_frames_equal(a, b, atol: float = 1e-5) -> None:
    """Same rows; float columns equal within ``atol`` (the pipeline's 'identical')."""
    import numpy as np

    assert list(a.columns) == list(b.columns)
    assert len(a) == len(b)
    for col in a.columns:
        x, y = a[col].to_numpy(), b[col].to_numpy()
        if x.dtype.kind == "f":
            assert np.allclose(x, y, atol=atol, equal_nan=True), col
        elif x.dtype == object and len(x) and isinstance(x[0], np.ndarray):
            assert np.allclose(np.stack(x), np.stack(y), atol=atol), col
        else:
            assert list(x) == list(y), col
