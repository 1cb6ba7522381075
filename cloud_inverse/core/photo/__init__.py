"""Photograph analysis (paper §4.1): loading (``load``, with the OpenEXR reader in
``exr``), the sky region (``sky_region``), the cloud mask (``cloud_mask``), the sky
behind the clouds (``poisson``: the Laplace fill), and ``analysis``, which runs them in
order and estimates c_in and the cloud histogram h_usr.

The API that callers use is re-exported here: ``from ..core.photo import analyze_photo``.
"""
from .load import WORK_MAX_SIDE, Photo, decode_image, load_photo, photo_from_array  # noqa: F401 (first: it sets OpenCV's environment)
from .sky_region import RegionSpec  # noqa: F401
from .analysis import PhotoAnalysis, analyze_photo, cloud_histogram, estimate_c_in  # noqa: F401

__all__ = ["WORK_MAX_SIDE", "Photo", "PhotoAnalysis", "RegionSpec", "analyze_photo", "cloud_histogram",
           "decode_image", "estimate_c_in", "load_photo", "photo_from_array"]
