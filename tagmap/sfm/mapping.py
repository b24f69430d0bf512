"""SfM step 3: incremental mapping (seeded); the model with the most registered images is kept."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

from tqdm import tqdm

from tagmap.errors import InputError


def needed_registrations(min_registered: float, n: int) -> int:
    """``min_registered`` as a count: a fraction (<= 1.0) of ``n`` frames, or a count."""
    if isinstance(min_registered, float) and min_registered <= 1.0:
        return max(2, int(math.ceil(min_registered * n))) if n >= 2 else n
    return int(min_registered)


def incremental_map(
    database: Path,
    image_root: Path,
    work: Path,
    n: int,
    needed: int,
    seed: int,
    known: bool,
    progress: bool,
    *,
    focal_ratio: tuple[float, float] = (0.1, 10.0),
    threads: int = -1,
):
    """The largest model of pycolmap's incremental mapper; InputError when too few images register.

    ``focal_ratio``: (min, max) focal length over the image's longer side; cameras outside are
    dropped by the mapper (pycolmap's ``min/max_focal_length_ratio``). ``threads``: the mapper's
    and bundle adjustment's threads (1: the same images and seed give the same model; -1: all
    cores, faster, and the model varies from run to run).

    Given intrinsics are trusted as calibrated: refining them lets bundle adjustment trade focal
    length against depth (on 7-Scenes it moved f from 585 to 538 and biased the depth-fitted
    scale by 3 %; fixed: 0.8 %), so focal lengths are refined only when they are not known.
    """
    import pycolmap

    opts = pycolmap.IncrementalPipelineOptions()
    opts.random_seed = int(seed)
    opts.mapper.random_seed = int(seed)
    opts.triangulation.random_seed = int(seed)
    opts.num_threads = int(threads)
    opts.mapper.num_threads = int(threads)
    opts.min_focal_length_ratio = opts.mapper.min_focal_length_ratio = float(focal_ratio[0])
    opts.max_focal_length_ratio = opts.mapper.max_focal_length_ratio = float(focal_ratio[1])
    opts.triangulation.min_focal_length_ratio = float(focal_ratio[0])
    opts.triangulation.max_focal_length_ratio = float(focal_ratio[1])
    opts.min_model_size = int(min(opts.min_model_size, max(2, needed)))
    opts.ba_refine_focal_length = not known
    opts.mapper.abs_pose_refine_focal_length = not known
    if known:
        opts.ba_refine_principal_point = False
        opts.ba_refine_extra_params = False
    models_dir = work / "models"
    shutil.rmtree(models_dir, ignore_errors=True)
    models_dir.mkdir()
    bar = tqdm(total=n, desc="sfm: registered images", unit="img", disable=not progress, leave=False)
    models = pycolmap.incremental_mapping(
        str(database), str(image_root), str(models_dir), options=opts, next_image_callback=lambda: bar.update(1)
    )
    bar.close()
    shutil.rmtree(models_dir, ignore_errors=True)
    if not models:
        raise InputError(
            f"{image_root}: SfM built no model from {n} images (too few matches); "
            "use overlapping, textured images or give poses"
        )
    rec = max(models.values(), key=lambda r: r.num_reg_images())
    n_reg = rec.num_reg_images()
    if n_reg < needed:
        sizes = sorted((r.num_reg_images() for r in models.values()), reverse=True)
        raise InputError(
            f"{image_root}: SfM registered only {n_reg} of {n} images (at least {needed} required; "
            f"model sizes {sizes}); add overlapping images or lower --sfm-min-registered"
        )
    return rec


def write_model(rec, target: Path) -> None:
    """Write a reconstruction to ``target`` atomically (a temporary folder renamed into place)."""
    tmp = target.with_name(f".{target.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    rec.write(str(tmp))
    old = target.with_name(f".{target.name}.old")
    shutil.rmtree(old, ignore_errors=True)
    if target.exists():
        target.rename(old)
    tmp.rename(target)
    shutil.rmtree(old, ignore_errors=True)
