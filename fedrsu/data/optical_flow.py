"""Camera optical flow and the paper's per-point static probability.

FedRSU (Sec. III-B, multi-modal loss) projects every LiDAR point of frame t-1 into the image,
reads the optical flow f_opt from frame t-1 to t at that pixel and sets
``s = exp(-alpha * ||f_opt||)``: static points (no image motion) get s near 1. The paper uses
RAFT; here the flow is OpenCV's DIS (dense inverse search), which runs on the CPU in tens of
milliseconds and needs no weights. ``alpha`` defaults to the reference implementation's 2.0
per pixel of the full-resolution image; flow computed on a down-scaled image is rescaled to
full-resolution pixels first.

Shared preprocessing: the converter (:mod:`fedrsu.data.rsusf.sample`) turns the released
per-point optical flow into ``s`` and the simulator computes the flow itself
(:func:`fedrsu.data.sim.camera.point_static_probability` projects its points into the rendered
frames), so this module knows no camera model.
"""
from __future__ import annotations

import numpy as np

DEFAULT_ALPHA = 2.0
DIS_PRESETS = {"ultrafast": "DISOPTICAL_FLOW_PRESET_ULTRAFAST", "fast": "DISOPTICAL_FLOW_PRESET_FAST",
               "medium": "DISOPTICAL_FLOW_PRESET_MEDIUM"}  # names of OpenCV's constants


def dis_flow(image1: np.ndarray, image2: np.ndarray, preset: str = "medium") -> np.ndarray:
    """Dense optical flow (H, W, 2) in pixels from ``image1`` to ``image2`` (uint8 grey images)."""
    if preset not in DIS_PRESETS:
        raise ValueError(f"unknown DIS preset '{preset}'; known: {sorted(DIS_PRESETS)}")
    if image1.shape != image2.shape or image1.dtype != np.uint8:
        raise ValueError(f"need two uint8 images of one shape, got {image1.shape} {image1.dtype} and {image2.shape}")
    import cv2  # here, not at module level: the processes that only train never load OpenCV

    return cv2.DISOpticalFlow_create(getattr(cv2, DIS_PRESETS[preset])).calc(image1, image2, None)


def static_probability(flow_px: np.ndarray, alpha: float = DEFAULT_ALPHA) -> np.ndarray:
    """s = exp(-alpha * ||f_opt||) per row of (n, 2) pixel flows (paper Sec. III-B)."""
    return np.exp(-alpha * np.linalg.norm(flow_px, axis=-1)).astype(np.float32)

