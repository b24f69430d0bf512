"""The floors of bench_pipeline.py, each run in a fresh process (one JSON line on stdout).

    python benchmarks/pipeline_floors.py tagging OUT [THREADS]   # the tagger's forward passes alone
    python benchmarks/pipeline_floors.py tsdf OUT           # TSDF integration alone
    python benchmarks/pipeline_floors.py sfm OUT            # pycolmap extraction, matching, mapping alone
    python benchmarks/pipeline_floors.py sfm_vs_defaults SCENE N   # this tree's SfM vs pycolmap defaults

OUT is a map built by this tree (``tagging``/``tsdf``: given poses; ``sfm``: photos); inputs
are decoded and prepared before the clock starts, the settings are the stage's own.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _map(out: Path):
    from tagmap.mapdir.artifacts import load_map

    manifest = json.loads((out / "manifest.json").read_text())
    return load_map(out), Path(manifest["scene"]["scene_dir"]), manifest


def _image(scene: Path, p: str) -> str:
    return p if Path(p).is_absolute() else str(scene / p)


def tagging(out: Path, threads: str = "0") -> dict:
    """The default tagger's forward passes over the frames the stage tagged (its kept
    viewpoints), batched as the stage batches them, on as many torch threads as the stage used
    (0: torch's default), inputs prepared beforehand."""
    import torch

    if int(threads) > 0:
        torch.set_num_threads(int(threads))
    from tagmap.filters import CropEnsemble
    from tagmap.imaging import load_rgb
    from tagmap.stages.tagging import forward_pass_kwargs
    from tagmap.taggers import create_tagger
    from tagmap.taggers.base import TaggerInput

    tm, scene, manifest = _map(out)
    vps = tm.viewpoints
    paths = [_image(scene, str(p)) for p, k in zip(vps.image_path, vps.kept, strict=True) if k]
    opts = manifest["parameters"]["tagging"]
    kwargs = forward_pass_kwargs({"batch_size": opts["batch_size"], "device": "cpu"})
    engine = CropEnsemble(create_tagger("efficientnet-lite0", **kwargs), tuple(opts["crop_fractions"]))
    passes = []
    for s in range(0, len(paths), opts["batch_size"]):
        batch = [TaggerInput(load_rgb(p), path=p) for p in paths[s : s + opts["batch_size"]]]
        passes.extend(x for _, x in engine.prepare_batch(batch)[1])
    model = engine.tagger.model
    with torch.inference_mode():
        model(torch.from_numpy(passes[0]).permute(0, 3, 1, 2))  # warm-up
        t0 = time.perf_counter()
        for x in passes:
            model(torch.from_numpy(x).permute(0, 3, 1, 2))
        forward = time.perf_counter() - t0
    return {"n_frames": len(paths), "views": int(sum(len(x) for x in passes)), "threads": torch.get_num_threads(),
            "forward_s": forward}  # fmt: skip


def tsdf(out: Path) -> dict:
    """TSDF integration of the mesh stage's frames (the keyframes) with its settings, depth and
    colour decoded beforehand; then the mesh extraction."""
    from tagmap.frames import read_frame_table
    from tagmap.mesh import DEFAULT_DEPTH_MAX_M, TsdfFusion, load_fusion_frame

    tm, scene, manifest = _map(out)
    ingest = out / manifest["stages"]["ingest"]["dir"] / "frames.json"
    frames = read_frame_table(ingest)
    kf = json.loads((out / manifest["stages"]["keyframes"]["dir"] / "keyframes.json").read_text())["keyframe_ids"]
    vps = tm.viewpoints
    mesh_opts = manifest["parameters"]["mesh"]
    cap = mesh_opts.get("mesh_depth_max_m") or frames.depth_max_m or DEFAULT_DEPTH_MAX_M
    row = {str(v): i for i, v in enumerate(vps.viewpoint_id)}
    loaded = [
        (*load_fusion_frame(frames.by_id(f), vps[row[f]].intrinsics, frames.depth_scale, cap), vps.T_world_cam[row[f]])
        for f in kf
        if f in row
    ]
    fusion = TsdfFusion(float(mesh_opts["mesh_voxel_m"]), cap)
    t0 = time.perf_counter()
    for depth, rgb, k, T in loaded:
        fusion.integrate(depth, rgb, k, T)
    t1 = time.perf_counter()
    fusion.extract()
    return {"n_frames": len(loaded), "integrate_s": t1 - t0, "extract_s": time.perf_counter() - t1}


def sfm(out: Path) -> dict:
    """pycolmap's steps alone with the poses stage's settings, on the photos of ``out``'s scene."""
    import pycolmap

    from tagmap.frames import read_frame_table
    from tagmap.sfm.extract import extract_features, known_cameras
    from tagmap.sfm.mapping import incremental_map
    from tagmap.sfm.match import match_features, matching_plan
    from tagmap.sfm.run import mapper_threads
    from tagmap.stages.options import PosesOptions

    _, _, manifest = _map(out)
    frames = read_frame_table(out / manifest["stages"]["ingest"]["dir"] / "frames.json")
    options = PosesOptions.from_dict(manifest["parameters"]["poses"])
    root = Path(frames[0].image_path).parent
    names = [Path(f.image_path).name for f in frames]
    pycolmap.logging.minloglevel = 2
    with tempfile.TemporaryDirectory() as tmp:
        db = Path(tmp) / "database.db"
        t0 = time.perf_counter()
        extract_features(db, root, names, dict(zip(names, frames, strict=True)), known_cameras(frames),
                         options.sfm_camera_mode, options.sfm_max_image_size)  # fmt: skip
        t1 = time.perf_counter()
        plan = matching_plan(options, frames, db)
        match_features(db, plan, options.sfm_seed)
        t2 = time.perf_counter()
        incremental_map(db, root, Path(tmp), len(frames), 2, options.sfm_seed, False, False,
                        focal_ratio=(options.sfm_min_focal_length_ratio, options.sfm_max_focal_length_ratio),
                        threads=mapper_threads(options, len(frames)))  # fmt: skip
        t3 = time.perf_counter()
    return {"extract_s": t1 - t0, "match_s": t2 - t1, "map_s": t3 - t2, "total_s": t3 - t0, "matching": plan.method}


def sfm_vs_defaults(scene: Path, n: str) -> dict:
    """This tree's SfM (``run_sfm`` with the default options) against pycolmap's own defaults on
    the same 7-Scenes images: registered frames, median camera-centre error after a similarity
    fit to the ground truth, seconds."""
    import shutil

    import pycolmap

    from tagmap.ingest import ingest_scene
    from tagmap.sfm import run_sfm, similarity_align

    count = int(n)
    frames = ingest_scene(scene, stride=max(1, 200 // count), max_frames=count, progress=False)
    gt = {f.frame_id: f.T_world_cam[:3, 3] for f in frames}

    def error(centres: dict[str, np.ndarray]) -> float | None:
        common = [f for f in centres if f in gt]
        if len(common) < 3:
            return None
        src, dst = np.stack([centres[f] for f in common]), np.stack([gt[f] for f in common])
        s, R, t = similarity_align(src, dst)
        return float(np.median(np.linalg.norm(src @ (s * R).T + t - dst, axis=1)))

    out: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        from dataclasses import replace

        no_poses = frames.with_frames([replace(f, T_world_cam=None) for f in frames])
        t0 = time.perf_counter()
        result = run_sfm(no_poses, Path(tmp) / "ours", progress=False)
        ours = {fid: T[:3, 3] for fid, T in result.poses.items()}
        out["this tree (run_sfm defaults)"] = {"registered": len(ours), "median_centre_error_m": error(ours),
                                               "seconds": time.perf_counter() - t0}  # fmt: skip
        work = Path(tmp) / "defaults"
        work.mkdir()
        root = Path(frames[0].image_path).parent
        names = [Path(f.image_path).name for f in frames]
        pycolmap.logging.minloglevel = 2
        t0 = time.perf_counter()
        pycolmap.extract_features(str(work / "db.db"), str(root), image_names=names)
        pycolmap.match_exhaustive(str(work / "db.db"))
        (work / "models").mkdir()
        models = pycolmap.incremental_mapping(str(work / "db.db"), str(root), str(work / "models"))
        seconds = time.perf_counter() - t0
        rec = max(models.values(), key=lambda r: r.num_reg_images()) if models else None
        stem = {name: f.frame_id for name, f in zip(names, frames, strict=True)}
        theirs = {}
        if rec is not None:
            for im in rec.images.values():
                if im.has_pose:
                    theirs[stem[im.name]] = np.asarray(im.cam_from_world().inverse().translation)
        out["pycolmap defaults"] = {"registered": len(theirs), "median_centre_error_m": error(theirs),
                                    "seconds": seconds}  # fmt: skip
        shutil.rmtree(work, ignore_errors=True)
    return out


def main() -> int:
    what, *args = sys.argv[1:]
    fn = {"tagging": tagging, "tsdf": tsdf, "sfm": sfm, "sfm_vs_defaults": sfm_vs_defaults}[what]
    print(json.dumps(fn(*[Path(args[0]), *args[1:]])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
