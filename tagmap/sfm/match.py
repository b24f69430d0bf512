"""SfM step 2: which image pairs to match, and matching them (COLMAP's own strategies).

``matching_plan`` chooses, for ``--sfm-matching auto`` (docs/pipeline.md, "SfM"):

- up to ``EXHAUSTIVE_MAX_FRAMES`` (40) images: **exhaustive** (every pair; for so few images a
  sequential window holds nearly as many pairs, and exhaustive also closes loops);
- a **sequence** (``tagmap.keyframes.sequence_kind``: a tracked capture, or file names that sort
  as a video): **sequential** pairs (each image with the next ``SEQUENTIAL_OVERLAP``, plus
  quadratic steps), with **loop detection** beyond ``LOOP_DETECTION_MIN_FRAMES`` images: every
  ``LOOP_DETECTION_PERIOD``-th image is also matched with its most similar images by a visual
  index (vocabulary tree);
- an **unordered** set up to ``EXHAUSTIVE_MAX_UNORDERED`` (250) images: exhaustive;
- a larger unordered set: pairs from **pose priors** (GPS in the images' EXIF, read into the
  database by extraction: ``spatial``) when most images have one, else **retrieval** pairs from
  the visual index (``vocab_tree``: each image with its ``RETRIEVAL_NEIGHBOURS`` most similar).

The visual index is ``--sfm-vocab-tree PATH`` when the user has one (a COLMAP vocabulary tree /
visual index file); none can be downloaded here, so otherwise one is built from the scan's own
SIFT descriptors (a sample of ``VOCAB_SAMPLE`` descriptors, ``VOCAB_WORDS`` visual words,
``pycolmap.VisualIndex``) into the work folder. Matching runs on every core (``num_threads=-1``).
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from tagmap.errors import InputError

EXHAUSTIVE_MAX_FRAMES = 40
EXHAUSTIVE_MAX_UNORDERED = 250
SEQUENTIAL_OVERLAP = 10
LOOP_DETECTION_MIN_FRAMES = 100
LOOP_DETECTION_PERIOD = 10
LOOP_DETECTION_IMAGES = 30
RETRIEVAL_NEIGHBOURS = 30
MIN_PRIOR_SHARE = 0.9  # spatial matching when this share of the images has a pose prior
VOCAB_WORDS = 1024
VOCAB_SAMPLE = 200_000
VOCAB_FILE = "visual_index.bin"
QUERY_FEATURES = 1024  # features per image in index queries (all of them cost as much as matching)
METHODS = ("auto", "sequential", "exhaustive", "spatial", "vocab_tree")


@dataclass(frozen=True)
class MatchPlan:
    """How the pairs are chosen: ``method`` (exhaustive | sequential | spatial | vocab_tree),
    whether sequential matching detects loops, the visual index (the user's or ``built``) and why."""

    method: str
    loop_detection: bool = False
    vocab_tree: str | None = None
    vocab_tree_source: str | None = None  # "given" (--sfm-vocab-tree) or "built" (from the scan)
    why: str = ""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def matching_method(matching: str, n_frames: int, sequence: bool = True) -> str:
    """The method ``auto`` resolves to for ``n_frames`` images (no database needed)."""
    if matching not in METHODS:
        raise InputError(f"matching {matching!r} is unknown; use one of {', '.join(METHODS)}")
    if matching != "auto":
        return matching
    if n_frames <= EXHAUSTIVE_MAX_FRAMES:
        return "exhaustive"
    if sequence:
        return "sequential"
    return "exhaustive" if n_frames <= EXHAUSTIVE_MAX_UNORDERED else "retrieval"


def _prior_share(database: Path) -> float:
    import pycolmap

    db = pycolmap.Database.open(str(database))
    try:
        n = db.num_images()
        return db.num_pose_priors() / n if n else 0.0
    finally:
        db.close()


def matching_plan(options, frames, database: Path, work_dir: Path | None = None) -> MatchPlan:
    """The pairs ``run_sfm`` matches (see the module docstring); the visual index is built into
    ``work_dir`` (default: beside the database) only when the plan needs one."""
    from tagmap.keyframes import sequence_kind

    n = len(frames)
    sequence, kind = sequence_kind(frames)
    method = matching_method(options.sfm_matching, n, sequence)
    why = f"--sfm-matching {options.sfm_matching}"
    if options.sfm_matching == "auto":
        why = f"auto: {n} images, {'a sequence' if sequence else 'unordered'} ({kind})"
    if method == "retrieval":
        if _prior_share(database) >= MIN_PRIOR_SHARE:
            method, why = "spatial", why + "; pose priors (EXIF GPS) for most images"
        else:
            method = "vocab_tree"
    loop = method == "sequential" and (n > LOOP_DETECTION_MIN_FRAMES or options.sfm_vocab_tree is not None)
    tree = source = None
    if loop or method == "vocab_tree":
        if options.sfm_vocab_tree:
            tree, source = str(Path(options.sfm_vocab_tree).expanduser()), "given"
            if not Path(tree).is_file():
                raise InputError(f"--sfm-vocab-tree {tree}: file not found; pass a COLMAP visual index file or drop it")
        else:
            tree = str(build_visual_index(database, Path(work_dir or database.parent) / VOCAB_FILE, options.sfm_seed))
            source = "built"
    return MatchPlan(method, loop, tree, source, why)


def build_visual_index(database: Path, path: Path, seed: int = 0) -> Path:
    """A visual index (vocabulary tree) of the database's own SIFT descriptors: an even sample of
    at most ``VOCAB_SAMPLE`` of them, clustered into ``VOCAB_WORDS`` words (fewer for small sets)."""
    import numpy as np
    import pycolmap

    db = pycolmap.Database.open(str(database))
    try:
        images = db.read_all_images()
        total = sum(db.num_descriptors_for_image(im.image_id) for im in images)
        per_image = max(1, VOCAB_SAMPLE // max(1, len(images))) if total > VOCAB_SAMPLE else None
        rng = np.random.default_rng(seed)
        parts = []
        for im in sorted(images, key=lambda im: im.image_id):
            d = np.asarray(db.read_descriptors(im.image_id).data)
            if per_image is not None and len(d) > per_image:
                d = d[np.sort(rng.choice(len(d), per_image, replace=False))]
            parts.append(d)
    finally:
        db.close()
    sample = np.ascontiguousarray(np.concatenate(parts).astype(np.float32))
    if len(sample) < 2:
        raise InputError(f"{database}: too few SIFT features to index; add textured, overlapping images")
    index = pycolmap.VisualIndex.create(128, 64)
    build = pycolmap.VisualIndex.BuildOptions()
    build.num_visual_words = int(min(VOCAB_WORDS, max(16, len(sample) // 256)))
    build.num_iterations = 10
    build.num_rounds = 1
    build.num_threads = -1
    index.build(build, pycolmap.FeatureDescriptorsFloat(pycolmap.FeatureExtractorType.SIFT, sample))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    index.write(str(tmp))
    os.replace(tmp, path)
    return path


def match_features(database: Path, plan: MatchPlan | str, seed: int = 0) -> None:
    """Match the plan's pairs on every core (CPU); geometric verification's RANSAC is seeded
    (``seed``), so the verified matches do not depend on which thread verified which pair
    (unseeded, they varied run to run)."""
    import pycolmap

    if isinstance(plan, str):  # the method alone (no loop detection, no index)
        plan = MatchPlan(plan)
    options = pycolmap.FeatureMatchingOptions()
    options.num_threads = -1
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = int(seed)
    db, device = str(database), pycolmap.Device.cpu
    if plan.method == "exhaustive":
        pycolmap.match_exhaustive(db, matching_options=options, verification_options=verification, device=device)
    elif plan.method == "sequential":
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = SEQUENTIAL_OVERLAP
        if plan.loop_detection and plan.vocab_tree:
            pairing.loop_detection = True
            pairing.loop_detection_period = LOOP_DETECTION_PERIOD
            pairing.loop_detection_num_images = LOOP_DETECTION_IMAGES
            pairing.vocab_tree_path = plan.vocab_tree
            pairing.loop_detection_max_num_features = QUERY_FEATURES
        pycolmap.match_sequential(
            db, matching_options=options, pairing_options=pairing, verification_options=verification, device=device
        )
    elif plan.method == "spatial":
        pycolmap.match_spatial(db, matching_options=options, verification_options=verification, device=device)
    elif plan.method == "vocab_tree":
        retrieval = pycolmap.VocabTreePairingOptions()
        retrieval.num_images = RETRIEVAL_NEIGHBOURS
        retrieval.vocab_tree_path = str(plan.vocab_tree)
        retrieval.max_num_features = QUERY_FEATURES
        pycolmap.match_vocabtree(
            db, matching_options=options, pairing_options=retrieval, verification_options=verification, device=device
        )
    else:
        raise InputError(f"matching {plan.method!r} is unknown; use one of {', '.join(METHODS)}")
    if plan.vocab_tree_source == "built" and plan.vocab_tree:
        Path(plan.vocab_tree).unlink(missing_ok=True)  # the scan's own index: not kept
