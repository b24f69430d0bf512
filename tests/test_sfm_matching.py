"""Which pairs SfM matches (issue 18 part 3): exhaustive for small sets, sequential with loop
detection for sequences, retrieval or pose priors for large unordered sets; the visual index built
from the scan's own features when the user has none (none can be downloaded)."""

from __future__ import annotations

import shutil

import pytest

from tagmap.errors import InputError
from tagmap.frames import Frame, FrameTable
from tagmap.sfm import match
from tagmap.sfm.match import MatchPlan, build_visual_index, match_features, matching_method, matching_plan
from tagmap.stages.options import PosesOptions


def _table(n: int, fmt: str = "image_folder", video: bool = True) -> FrameTable:
    names = [f"frame_{i:05d}.jpg" if video else f"IMG_{(i * 7919) % 100003}.jpg" for i in range(n)]
    return FrameTable([Frame(f"f{i}", f"/scene/{name}") for i, name in enumerate(names)], source_format=fmt)


@pytest.mark.parametrize(
    "n, sequence, expected",
    [(25, True, "exhaustive"), (40, False, "exhaustive"), (41, True, "sequential"), (200, False, "exhaustive"),
     (251, False, "retrieval"), (2000, True, "sequential")],
)  # fmt: skip
def test_auto_matching_by_size_and_order(n, sequence, expected):
    assert matching_method("auto", n, sequence) == expected
    assert matching_method("exhaustive", 2000, True) == "exhaustive"
    with pytest.raises(InputError, match="matching 'fast' is unknown"):
        matching_method("fast", 10)


def test_small_sets_need_no_database_and_no_index(tmp_path):
    plan = matching_plan(PosesOptions(), _table(25), tmp_path / "missing.db")
    assert plan == MatchPlan("exhaustive", why=plan.why) and "25 images, a sequence" in plan.why
    plan = matching_plan(PosesOptions(), _table(60), tmp_path / "missing.db")
    assert plan.method == "sequential" and not plan.loop_detection and plan.vocab_tree is None


def test_a_vocab_tree_the_user_names_must_exist(tmp_path):
    with pytest.raises(InputError, match=r"--sfm-vocab-tree .*nope.bin: file not found"):
        matching_plan(PosesOptions(sfm_vocab_tree=str(tmp_path / "nope.bin")), _table(60), tmp_path / "db.db")


@pytest.fixture(scope="module")
def kitchen_db(sevenscenes, tmp_path_factory):
    """SIFT features of 24 7-Scenes frames (every 4th of the first 96) at 320 px."""
    from tagmap.ingest import ingest_scene
    from tagmap.sfm.extract import extract_features, known_cameras

    frames = ingest_scene(sevenscenes, stride=4, max_frames=24, ignore_poses=True, progress=False)
    work = tmp_path_factory.mktemp("match")
    root = sevenscenes / "frames"
    names = [f.image_path.rsplit("/", 1)[-1] for f in frames]
    extract_features(work / "db.db", root, names, dict(zip(names, frames, strict=True)), known_cameras(frames),
                     "auto", 320)  # fmt: skip
    return frames, work / "db.db"


def _pairs(db_path) -> int:
    import pycolmap

    db = pycolmap.Database.open(str(db_path))
    try:
        return db.num_verified_image_pairs()
    finally:
        db.close()


def test_loop_detection_and_retrieval_with_an_index_built_from_the_scan(kitchen_db, tmp_path, monkeypatch):
    import pycolmap

    frames, db = kitchen_db
    index = build_visual_index(db, tmp_path / "index.bin")
    assert index.is_file() and pycolmap.VisualIndex.read(str(index)).num_visual_words() >= 16
    # a "long" sequence: sequential pairs plus loops found through the scan's own index
    monkeypatch.setattr(match, "LOOP_DETECTION_MIN_FRAMES", 10)
    monkeypatch.setattr(match, "EXHAUSTIVE_MAX_FRAMES", 5)
    monkeypatch.setattr(match, "SEQUENTIAL_OVERLAP", 2)
    monkeypatch.setattr(match, "LOOP_DETECTION_PERIOD", 1)
    seq = tmp_path / "seq.db"
    shutil.copy(db, seq)
    plan = matching_plan(PosesOptions(), frames, seq, tmp_path)
    assert plan.method == "sequential" and plan.loop_detection and plan.vocab_tree_source == "built"
    match_features(seq, plan)
    assert not (tmp_path / match.VOCAB_FILE).exists()  # the built index is not kept
    plain = tmp_path / "plain.db"
    shutil.copy(db, plain)
    match_features(plain, MatchPlan("sequential"))
    assert _pairs(seq) > _pairs(plain) > 0  # loop detection matched pairs beyond the window
    # a large unordered set: retrieval pairs from the index the user gave
    monkeypatch.setattr(match, "EXHAUSTIVE_MAX_UNORDERED", 10)
    monkeypatch.setattr(match, "RETRIEVAL_NEIGHBOURS", 5)
    unordered = _table(len(frames), video=False)  # names that do not sort as a video
    ret = tmp_path / "ret.db"
    shutil.copy(db, ret)
    plan = matching_plan(PosesOptions(sfm_vocab_tree=str(index)), unordered, ret, tmp_path)
    assert plan.method == "vocab_tree" and plan.vocab_tree_source == "given" and "unordered" in plan.why
    match_features(ret, plan)
    assert index.is_file() and 0 < _pairs(ret) <= 24 * 5
