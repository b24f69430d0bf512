"""The paper's algorithm stays selectable and bit-identical (issue 13).

``tests/data/paper_golden.json`` holds the proposals that the code of main d33c833 (before issue
13's options existed) gave for the inputs below: a seeded synthetic map (plain, confidence
weighted, top-3) and the procedural apartment seed 3 (2 rooms, 20 frames 160x120, labels tagger
with the crop ensemble, built by ``tagmap.evaluation.mapping``). The paper preset must give the
same rows, every float to the last bit.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from viewpoint_helpers import viewpoint_table

GOLDEN = json.loads((Path(__file__).parent / "data" / "paper_golden.json").read_text())


def synthetic_map():
    from tagmap.tag_map import TagMap
    from tagmap.viewpoints import look_at

    rng = np.random.default_rng(1234)
    n = 90
    objects = {  # tag -> object centres (several: a multi-instance tag)
        "chair": [(1.0, 1.0, 0.5), (4.2, 3.1, 0.5), (4.6, 3.4, 0.5)],
        "table": [(4.4, 3.3, 0.7)],
        "lamp": [(0.5, 4.5, 1.4)],
        "window": [(3.0, 5.0, 1.5), (6.0, 2.5, 1.5)],
        "couch": [(2.0, 0.4, 0.4)],
    }
    poses, tags, vids, conf = [], [], [], []
    for i in range(n):
        eye = np.array([rng.uniform(0.5, 5.5), rng.uniform(0.5, 4.5), rng.uniform(1.2, 1.7)])
        target = np.array([rng.uniform(0, 6), rng.uniform(0, 5), rng.uniform(0.2, 1.2)])
        T = look_at(eye, target)
        poses.append(T)
        R, t = T[:3, :3], T[:3, 3]
        for tag, centres in objects.items():
            for c in centres:
                x = R.T @ (np.asarray(c) - t)
                if 0.3 < x[2] < 4.5 and abs(x[0] / x[2]) < 0.5 and abs(x[1] / x[2]) < 0.375:
                    tags.append(tag)
                    vids.append(f"v{i:02d}")
                    conf.append(float(rng.uniform(0.2, 1.0)))
                    break
    far = rng.uniform(2.5, 5.0, n)
    far[3] = np.nan
    kept = [i % 11 != 5 for i in range(n)]
    vt = viewpoint_table(
        poses, fx=160.0, width=160, height=120, far=far, depth_mean=2.0, kept=kept,
        filter_reason=[None if k else "near" for k in kept], ids=[f"v{i:02d}" for i in range(n)],
    )  # fmt: skip
    return TagMap(vt, tags, vids, conf)


def rows(table) -> list[dict]:
    return [{k: (None if isinstance(v, float) and np.isnan(v) else v) for k, v in r.items()} for r in table.to_pylist()]


def paper(**more):
    from tagmap.localization.options import LocalizationOptions

    return LocalizationOptions.preset("paper", **more)


@pytest.mark.parametrize(
    "key,more",
    [("synthetic", {}), ("synthetic_weighted", {"weight_by_confidence": True}), ("synthetic_top3", {"top_k": 3})],
)
def test_paper_preset_gives_the_earlier_proposals_bit_for_bit(key, more):
    from tagmap.localization import localize_all

    assert rows(localize_all(synthetic_map(), paper(**more))) == GOLDEN[key]


def test_paper_preset_on_a_procedural_apartment(tmp_path):
    from tagmap.evaluation.mapping import build_evaluation_map, map_options
    from tagmap.scenes.procedural import generate_scene

    scene = generate_scene(tmp_path / "scene", seed=3, n_rooms=2, n_frames=20, width=160, height=120, progress=False)
    _, props = build_evaluation_map(
        scene, options=map_options(crop_ensemble=True, room_inference=False)[0], params=paper()
    )
    assert rows(props) == GOLDEN["procedural_seed3"]
