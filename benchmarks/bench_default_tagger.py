"""What the offline default tagger (EfficientNet-Lite0) gets right, per class, before and after.

1. ScanNet scene0000_00 (``shared/data/scannet_scene0000_00_mmdet3d``): its three real posed
   colour images, with the labelled mesh vertices projected into each (a ray-cast z-buffer of
   per-vertex splats, ``tagmap.evaluation.simulate.SplatRenderer``, at 1/4 resolution). A nyu40
   class is *present* in an image when it covers at least ``--min-share`` of the pixels; the
   tags that count for it are those of ``data/class_tags/scannet_nyu40.tsv`` (sofa -> couch,
   refrigerator -> fridge, ...). Per class: images where it is present / where a counting tag was
   reported. Every reported tag that counts for no present class is a false tag (listed).
2. Photos without labels, to see what the tagger says on real indoor photos of other rooms: the
   25 Mip-NeRF 360 "kitchen" photos and every 10th 7-Scenes "redkitchen" frame. Reported: the
   most frequent tags, and how many reported tags come from ImageNet classes that are implausible
   indoors (data/imagenet_indoor.tsv).

Configurations: ``before`` (the tagger as it was: probability floor 0.1, every ImageNet class
alike) and ``after`` (the current defaults). Both run as the pipeline runs them (crop ensemble on)
and as a single pass. Nothing here was tuned to these images: the settings were chosen from the
classes' meaning (docs/taggers.md says how), then measured once.

    .venv/bin/python benchmarks/bench_default_tagger.py [--min-share 0.01] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections import Counter
from pathlib import Path

import numpy as np

SHARED = Path(os.environ.get("TAGMAP_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
SCANNET = SHARED / "scannet_scene0000_00_mmdet3d" / "instance_data" / "scene0000_00"
MIPNERF = SHARED / "mipnerf360_kitchen_vggsfm" / "images"
SEVENSCENES = SHARED / "7scenes_redkitchen_tsdf_subset" / "frames"

CONFIGS = {
    # the tagger before this change: one floor for every class
    "before": {"probability_floor": 0.1, "implausible_floor": None},
    # the current defaults (EfficientNetLite0Tagger's constructor)
    "after": {},
    # measured, not adopted (docs/taggers.md): a higher floor, a finer crop grid (2x the views)
    "after, floor 0.2": {"probability_floor": 0.2},
    "after, 3x3 crops": {"grid": 3},
}
# RAM has no plain "desk" (it has office / computer / writing desk) and calls shelving a
# bookshelf; data/class_tags/scannet_nyu40.tsv lists only "desk" and "shelves"/"shelf" for them.
RAM_SPELLINGS = {14: {"office desk", "computer desk", "writing desk"}, 15: {"bookshelf", "bookcase"}}


def scannet_truth(min_share: float) -> list[dict]:
    """Per real image: its RGB array, and nyu40 id -> pixel share of the classes present."""
    import open3d as o3d
    from PIL import Image

    from tagmap.evaluation.scannet import read_mmdet3d
    from tagmap.evaluation.simulate import pixel_rays

    scene = read_mmdet3d(SCANNET)
    intr = scene.intrinsics.scaled(scene.intrinsics.width // 4, scene.intrinsics.height // 4)
    raycaster = scene.surface.raycaster
    dirs_cam = pixel_rays(intr)
    out = []
    for image in scene.images:
        R, t = image.T_world_cam[:3, :3], image.T_world_cam[:3, 3]
        dirs = dirs_cam @ R.T
        rays = np.concatenate([np.broadcast_to(t, dirs.shape), dirs], axis=1).astype(np.float32)
        ans = raycaster.cast_rays(o3d.core.Tensor(rays))
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        hit = (prim >= 0) & (prim < 2 * len(scene.vertices)) & np.isfinite(ans["t_hit"].numpy())
        semantic = np.where(hit, scene.semantic[np.where(hit, prim // 2, 0)], 0)
        ids, counts = np.unique(semantic[semantic > 0], return_counts=True)
        shares = {int(i): float(c) / semantic.size for i, c in zip(ids, counts) if c / semantic.size >= min_share}
        with Image.open(image.path) as im:
            rgb = np.asarray(im.convert("RGB"))
        out.append({"name": Path(image.path).name, "rgb": rgb, "present": shares})
    return out


def make_taggers(config: dict) -> dict:
    from tagmap.filters import CropEnsemble
    from tagmap.taggers import create_tagger

    tagger = create_tagger("efficientnet-lite0", batch_size=4, **config)
    return {"single pass": tagger, "crop ensemble": CropEnsemble(tagger)}


def per_class(truth: list[dict], outputs: list[list[tuple[str, float]]]) -> tuple[dict, list[str], int]:
    """class -> [present, found]; false tags; reported tags in total."""
    from tagmap.evaluation.ground_truth import read_nyu40_table

    names, class_tags = read_nyu40_table()
    table: dict[str, list[int]] = {}
    false_tags: list[str] = []
    reported = 0
    for item, tags in zip(truth, outputs):
        said = {t for t, _ in tags}
        reported += len(said)
        counted: set[str] = set()
        for nyu, _share in item["present"].items():
            ok = class_tags.get(nyu, {names.get(nyu, str(nyu))}) | RAM_SPELLINGS.get(nyu, set())
            row = table.setdefault(names.get(nyu, str(nyu)), [0, 0])
            row[0] += 1
            if said & ok:
                row[1] += 1
            counted |= ok
        false_tags += [f"{t} ({item['name']})" for t in sorted(said - counted)]
    return table, false_tags, reported


def photos(folder: Path, pattern: str, every: int) -> list[np.ndarray]:
    from tagmap.imaging import load_rgb

    return [load_rgb(p) for p in sorted(folder.glob(pattern))[::every]]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--min-share", type=float, default=0.01, help="pixel share for a class to count as present")
    parser.add_argument("--json", help="also write the figures here")
    args = parser.parse_args(argv)
    import torch

    from tagmap.taggers.base import TaggerInput

    torch.set_num_threads(1)
    truth = scannet_truth(args.min_share)
    implausible_only = implausible_only_tags()
    unlabelled = {
        "Mip-NeRF 360 kitchen (25 photos)": photos(MIPNERF, "*.png", 1),
        "7-Scenes redkitchen (every 10th of 200)": photos(SEVENSCENES, "*.color.jpg", 10),
    }
    results: dict = {"min_share": args.min_share, "images": [t["name"] for t in truth], "configs": {}}
    for config_name, config in CONFIGS.items():
        for mode, tagger in make_taggers(config).items():
            key = f"{config_name}, {mode}"
            outputs = tagger.tag_batch([TaggerInput(image=t["rgb"], path=t["name"]) for t in truth])
            table, false_tags, reported = per_class(truth, outputs)
            entry = {
                "per_class": table,
                "false_tags": false_tags,
                "reported": reported,
                "tags_per_image": [[t for t, _ in o] for o in outputs],
                "unlabelled": {},
            }
            for label, images in unlabelled.items():
                outs = tagger.tag_batch([TaggerInput(image=im) for im in images])
                counts = Counter(t for o in outs for t, _ in o)
                entry["unlabelled"][label] = {
                    "images": len(images),
                    "reported": sum(counts.values()),
                    "from_implausible_classes": sum(c for t, c in counts.items() if t in implausible_only),
                    "top": counts.most_common(12),
                }
            results["configs"][key] = entry
    print_report(results)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


def implausible_only_tags() -> set[str]:
    """Tags that only indoor-implausible ImageNet classes map to (``dog``, ``jeep``, ``volcano``)."""
    from tagmap.taggers.efficientnet import load_indoor_table, load_tag_table

    indoor, class_tags = load_indoor_table(), load_tag_table()
    plausible = {t for (ok, _), tags in zip(indoor, class_tags) if ok for t in tags}
    return {t for (ok, _), tags in zip(indoor, class_tags) if not ok for t in tags} - plausible


def print_report(results: dict) -> None:
    configs = results["configs"]
    classes = sorted(
        {c for e in configs.values() for c in e["per_class"]},
        key=lambda c: -max(e["per_class"].get(c, [0, 0])[0] for e in configs.values()),
    )
    print(
        f"ScanNet scene0000_00, {len(results['images'])} real images, classes covering >= "
        f"{results['min_share']:.0%} of the pixels; cell = images where the class is present / found"
    )
    header = ["class", *configs]
    rows = [
        [c, *[("{1}/{0}".format(*e["per_class"][c]) if c in e["per_class"] else "-") for e in configs.values()]]
        for c in classes
    ]
    rows.append(
        [
            "found, all classes",
            *[
                f"{sum(v[1] for v in e['per_class'].values())}/{sum(v[0] for v in e['per_class'].values())}"
                for e in configs.values()
            ],
        ]
    )
    rows.append(["false tags", *[str(len(e["false_tags"])) for e in configs.values()]])
    rows.append(["reported tags", *[str(e["reported"]) for e in configs.values()]])
    widths = [max(len(str(r[i])) for r in rows + [header]) for i in range(len(header))]
    for r in [header] + rows:
        print("  ".join(str(x).ljust(w) for x, w in zip(r, widths)))
    for key, e in configs.items():
        print(f"\n{key}: false tags: {', '.join(e['false_tags']) or '(none)'}")
        for label, u in e["unlabelled"].items():
            top = ", ".join(f"{t} {n}" for t, n in u["top"])
            print(
                f"  {label}: {u['reported']} tags, {u['from_implausible_classes']} from indoor-implausible classes; "
                f"top: {top}"
            )


if __name__ == "__main__":
    sys.exit(main())
