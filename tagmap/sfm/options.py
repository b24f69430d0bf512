"""``PosesOptions``: the settings of the poses stage (given poses, or pycolmap SfM in metres).

Declared with the options machinery (``tagmap.options``) beside the code that reads them
(``tagmap.sfm.run``, ``tagmap.sfm.match``); ``tagmap.stages.options`` puts them into
``BuildOptions`` as the ``poses`` stage. Field names are the Luigi parameter names (a public
contract). Standard library only: the CLI builds its flags from this class without numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

from tagmap.options import Options, option

POSE_MODES = ("auto", "sfm", "sfm-aligned")
SFM_MATCHING = ("auto", "sequential", "exhaustive", "spatial", "vocab_tree")
SFM_CAMERA_MODES = ("auto", "single", "per_image")
SFM_DETERMINISTIC = ("auto", "on", "off")


@dataclass(frozen=True)
class PosesOptions(Options):
    """Stage 2 (poses): given poses, or pycolmap SfM in metres."""

    STAGE = "poses"

    poses: str = option(
        "auto",
        "auto: given poses when every frame has one, else SfM; sfm: ignore given poses; "
        "sfm-aligned: SfM, then a similarity fit onto the given poses",
        choices=POSE_MODES,
    )
    sfm_matching: str = option(
        "auto",
        "SfM matching: auto (exhaustive up to 40 images; sequences: sequential, with loop detection beyond 100; "
        "unordered sets: exhaustive up to 250, then spatial from pose priors or vocab_tree retrieval), sequential, "
        "exhaustive, spatial, vocab_tree",
        choices=SFM_MATCHING,
    )
    sfm_vocab_tree: str | None = option(
        None,
        "a COLMAP visual index (vocabulary tree) file for loop detection and retrieval; default: one is built "
        "from the scan's own features when needed",
        example="/models/vocab_tree_faiss_flickr100K_words256K.bin",
    )
    sfm_camera_mode: str = option(
        "auto",
        "SfM cameras: auto (one per folder, image size and EXIF camera), single (one shared camera), per_image",
        choices=SFM_CAMERA_MODES,
    )
    sfm_max_image_size: int = option(1024, "SfM works on images downscaled to this longest side (pixels)", minimum=1)
    sfm_min_registered: float = option(
        0.5,
        "fail when SfM registers fewer than this fraction of the frames (a number above 1: a count)",
        exclusive_minimum=0.0,
    )
    sfm_seed: int = option(0, "random seed of SfM (pycolmap)")
    sfm_deterministic: str = option(
        "auto",
        "same images and seed, same poses: the mapper runs on one thread (extraction and matching use all "
        "cores); auto: on up to 300 images, off beyond (faster, poses vary slightly between runs)",
        choices=SFM_DETERMINISTIC,
    )
    sfm_min_focal_length_ratio: float = option(
        0.25,
        "SfM drops cameras whose focal length is under this many times the image's longer side (ultra-wide: 0.35)",
        exclusive_minimum=0.0,
    )
    sfm_max_focal_length_ratio: float = option(
        4.0,
        "SfM drops cameras whose focal length is over this many times the image's longer side (3x tele: 2.1)",
        exclusive_minimum=0.0,
    )
    scale: float | None = option(
        None,
        "metres per SfM (or input COLMAP model) unit; unset or auto: from depth when the frames have it, else "
        "estimated from the camera height and floor-to-ceiling height (data/scale_priors.tsv)",
        exclusive_minimum=0.0,
        example=1.0,
        unset_words=("auto",),
    )
    camera_height_m: float | None = option(
        None,
        "height of the camera above the floor in metres (a robot's): the metric scale of a model without depth "
        "then comes from it instead of a hand-held capture's typical 1.40 m",
        exclusive_minimum=0.0,
        example=0.6,
    )
    assume_metric: bool = option(False, "accept an SfM (or input COLMAP) model as metric without depth or --scale")
    max_scene_extent_m: float = option(
        100.0,
        "the build fails when the posed scene is wider than this many metres (an indoor scene is not; a failed "
        "metric scale makes it so); raise it for a large site",
        exclusive_minimum=0.0,
    )

    def _problems(self) -> list[tuple[str, str]]:
        if self.sfm_min_focal_length_ratio >= self.sfm_max_focal_length_ratio:
            return [
                (
                    "sfm_min_focal_length_ratio",
                    f"{self.sfm_min_focal_length_ratio:g} must be below --sfm-max-focal-length-ratio "
                    f"{self.sfm_max_focal_length_ratio:g}; pass a smaller minimum",
                )
            ]
        return []


SfmOptions = PosesOptions  # the name before issue 19 (the options are the poses stage's)
