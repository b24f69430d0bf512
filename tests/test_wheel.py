"""The package installs as a wheel and works from a folder outside the repository: schemas, data
(the default tagger's class names), the pipeline's luigi.cfg (exit codes) all come with it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import sysconfig
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def test_every_package_folder_is_listed_in_pyproject():
    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {
        ".".join(p.parent.relative_to(REPO).parts)
        for top in ("tagmap", "pipeline")
        for p in (REPO / top).rglob("__init__.py")
        if "__pycache__" not in p.parts
    }
    assert found <= listed, sorted(found - listed)


@pytest.fixture(scope="module")
def wheel_env(tmp_path_factory) -> Path:
    """A fresh venv with only the built wheel installed; the dependencies are reused from this
    venv through a .pth file (its own editable install of tagmap is not seen: .pth files are
    only read in site directories)."""
    root = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(root / "dist"),
            str(REPO),
        ],
        check=True,
        capture_output=True,
        text=True,
        timeout=600,
    )
    (wheel,) = (root / "dist").glob("tagmap-*.whl")
    env_dir = root / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(env_dir)], check=True, timeout=120)
    py = env_dir / "bin" / "python"
    site = subprocess.run(
        [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    Path(site, "reuse-dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(py), "install", "-q", "--no-deps", str(wheel)],
        check=True,
        capture_output=True,
        text=True,
        timeout=600,
    )
    return env_dir


def _run(env_dir: Path, args: list[str], cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "LUIGI_CONFIG_PATH")}
    env["OMP_NUM_THREADS"] = "1"
    return subprocess.run(
        [str(env_dir / "bin" / "python"), *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
    )


def test_wheel_builds_and_queries_a_map_outside_the_repository(wheel_env, tmp_path):
    work = tmp_path / "elsewhere"
    work.mkdir()
    where = _run(wheel_env, ["-c", "import tagmap, pipeline; print(tagmap.__file__); print(pipeline.__file__)"], work)
    assert where.returncode == 0, where.stderr
    assert all(str(wheel_env) in line and str(REPO) not in line for line in where.stdout.split()), where.stdout
    version = _run(wheel_env, ["-m", "tagmap", "--version"], work)
    assert version.returncode == 0 and version.stdout.strip() == "tagmap 0.1.0"

    scene = _run(wheel_env, ["-m", "tagmap", "generate-scene", "scene", "--rooms", "1", "--frames", "6",
                             "--width", "96", "--height", "72", "--quiet"], work)  # fmt: skip
    assert scene.returncode == 0, scene.stderr
    build = _run(wheel_env, ["-m", "luigi", "--module", "pipeline", "BuildTagMap", "--scene-dir", "scene",
                             "--out-dir", "out", "--tagger-threads", "1", "--local-scheduler"], work)  # fmt: skip
    assert build.returncode == 0, build.stdout[-2000:] + build.stderr[-2000:]
    tags = _run(wheel_env, ["-m", "tagmap", "tags", "out", "--json"], work)
    assert tags.returncode == 0, tags.stderr
    counts = json.loads(tags.stdout)
    assert counts, "the map has tags"
    tag = next(iter(counts))
    located = _run(wheel_env, ["-m", "tagmap", "localize", "out", tag, "--json"], work)
    assert located.returncode == 0 and json.loads(located.stdout), located.stderr
    # the default tagger reads its ImageNet class names from the installed package data
    image = sorted((work / "scene" / "images").iterdir())[0]
    tagged = _run(wheel_env, ["-m", "tagmap", "tag", str(image), "--json"], work)
    assert tagged.returncode == 0, tagged.stderr
    assert json.loads(tagged.stdout)[0]["image"] == str(image)

    # a failed build exits non-zero: the [retcode] section comes with the package
    (work / "empty").mkdir()
    failed = _run(wheel_env, ["-m", "luigi", "--module", "pipeline", "BuildTagMap", "--scene-dir", "empty",
                              "--out-dir", "out_empty", "--local-scheduler"], work)  # fmt: skip
    assert failed.returncode == 30, failed.stderr[-2000:]
    assert any(
        line.startswith("tagmap: error: ") and "scene folder is empty" in line for line in failed.stderr.splitlines()
    )
