"""The Dockerfile: hadolint passes; it installs the runtime requirements with the pins `make setup`
uses, then the tagmap wheel, and no development tools."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DOCKERFILE = REPO / "Dockerfile"


def _hadolint() -> str:
    exe = Path(sys.executable).with_name("hadolint")
    return str(exe) if exe.exists() else (shutil.which("hadolint") or "hadolint")


def test_hadolint_passes():
    proc = subprocess.run([_hadolint(), str(DOCKERFILE)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def _pip_installs(text: str) -> list[str]:
    """The argument lists of every `pip install` in a Makefile recipe or Dockerfile RUN line."""
    found = []
    for m in re.finditer(r"pip install ([^\n&;]*)", text.replace("\\\n", " ")):
        args = [a for a in m.group(1).split() if a not in ("-q", "--quiet", "--upgrade", "pip", ">/dev/null")]
        found.append(" ".join(args))
    return found


def test_image_installs_the_runtime_requirements_and_the_wheel_only():
    docker = _pip_installs(DOCKERFILE.read_text())
    make = _pip_installs((REPO / "Makefile").read_text())
    assert "-r requirements.txt -r requirements-dev.txt -c constraints.txt" in make
    assert "--no-deps -e ." in make
    # the image: runtime requirements with the same constraints, then the wheel without dependencies
    assert docker == [
        "-r /tmp/requirements/requirements.txt -c /tmp/requirements/constraints.txt",
        "--no-deps /tmp/dist/tagmap-*.whl",
    ], docker
    text = DOCKERFILE.read_text()
    assert "requirements-dev" not in text
    assert "COPY requirements.txt constraints.txt" in text
    assert re.search(r"^RUN pip wheel --no-deps -w /dist \.$", text, flags=re.M)
    # no test or lint tool is a runtime requirement
    runtime = (REPO / "requirements.txt").read_text()
    for tool in ("pytest", "ruff", "mypy", "hadolint", "duckdb", "pandas", "sentence-transformers", "scikit-learn"):
        assert not re.search(rf"^{tool}==", runtime, flags=re.M), tool


def test_dockerfile_runs_the_pipeline_as_non_root_with_libusb():
    text = DOCKERFILE.read_text()
    users = re.findall(r"^USER\s+(\S+)", text, flags=re.M)
    assert users and users[-1].split(":")[0] not in ("root", "0")
    assert re.search(r"apt-get install[^\n]*libusb-1\.0-0", text)
    entry = re.findall(r"^ENTRYPOINT\s+(.+)$", text, flags=re.M)
    assert entry == ['["luigi", "--module", "pipeline"]']
    # the wheel is built from what the package needs (pipeline/ holds luigi.cfg)
    for needed in ("pyproject.toml", "pipeline", "tagmap", "schemas", "data"):
        assert re.search(rf"^COPY[^\n]*\b{re.escape(needed)}\b", text, flags=re.M), needed
    # an output folder the image's user can write (README: chown 1000 OUT or --user)
    assert "chown 1000:1000 /models /out" in text


def test_dockerfile_keeps_models_in_a_volume_the_user_owns():
    """`tagmap models download` in one container, `--tagger ram_plus` in the next (README)."""
    text = DOCKERFILE.read_text()
    assert re.search(r"^VOLUME /models$", text, flags=re.M)
    assert "chown 1000:1000 /models" in text
    assert "HF_HOME=/models/huggingface" in text and "TAGMAP_MODELS=/models/tagmap" in text
