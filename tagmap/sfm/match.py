"""SfM step 2: feature matching, exhaustive for small sets and sequential for ordered sequences."""

from __future__ import annotations

from pathlib import Path

from tagmap.errors import InputError

EXHAUSTIVE_MAX_FRAMES = 40
SEQUENTIAL_OVERLAP = 10


def matching_method(matching: str, n_frames: int) -> str:
    """``auto``: exhaustive up to 40 frames, else sequential."""
    if matching == "auto":
        matching = "exhaustive" if n_frames <= EXHAUSTIVE_MAX_FRAMES else "sequential"
    if matching not in ("exhaustive", "sequential"):
        raise InputError(f"matching {matching!r} is unknown; use auto, exhaustive or sequential")
    return matching


def match_features(database: Path, matching: str, seed: int = 0) -> None:
    """Match on all cores; geometric verification's RANSAC is seeded (``seed``), so the verified
    matches do not depend on which thread verified which pair (unseeded, they varied run to run)."""
    import pycolmap

    options = pycolmap.FeatureMatchingOptions()
    options.num_threads = -1
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = int(seed)
    if matching == "exhaustive":
        pycolmap.match_exhaustive(
            str(database), matching_options=options, verification_options=verification, device=pycolmap.Device.cpu
        )
    else:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = SEQUENTIAL_OVERLAP
        pycolmap.match_sequential(
            str(database),
            matching_options=options,
            pairing_options=pairing,
            verification_options=verification,
            device=pycolmap.Device.cpu,
        )
