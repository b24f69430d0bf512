"""Tagger-agnostic filters: the crop ensemble (``crop_ensemble``) and the depth filter
(``depth_filter``) of the paper."""

from tagmap.filters.crop_ensemble import DEFAULT_CROP_FRACTIONS, CropEnsemble, centre_crop_box, crop_input
from tagmap.filters.depth_filter import DEFAULT_MIN_DEPTH_M, depth_filter, depth_filter_arrays

__all__ = [
    "DEFAULT_CROP_FRACTIONS",
    "DEFAULT_MIN_DEPTH_M",
    "CropEnsemble",
    "centre_crop_box",
    "crop_input",
    "depth_filter",
    "depth_filter_arrays",
]
