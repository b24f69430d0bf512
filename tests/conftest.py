"""Shared fixtures. Real third-party data is read from ../shared/data (never copied here)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("TAGMAP_SHARED_DATA", REPO.parent / "shared" / "data"))

# One thread per process: CI has 2 cores and tests may run beside other processes.
os.environ.setdefault("OMP_NUM_THREADS", "1")
try:
    import torch

    torch.set_num_threads(1)
except ImportError:  # pragma: no cover
    pass


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.fail(f"{SHARED_DATA} not found: tests read real data from ../shared/data beside the repository")
    return SHARED_DATA


@pytest.fixture(scope="session")
def sevenscenes(shared_data) -> Path:
    return shared_data / "7scenes_redkitchen_tsdf_subset"
