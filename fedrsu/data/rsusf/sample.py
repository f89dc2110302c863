"""One released RSU-SF sample file -> one validated :class:`ScenePair`.

Key variants (reference loader ``datasets/scene_flow.py``, notes section 2.2):

* training: ``pc1`` (N1, >=3), ``pc2`` (N2, >=3); only xyz is kept.
* validation/test: also ``flow`` (N1, 3), the ground-truth flow of pc1, and
  ``mask1_tracks_flow`` / ``mask2_tracks_flow``, integer indices (or boolean masks) of the
  points inside tracked boxes; they become ``tracked1`` / ``tracked2``.
* camera (``*_cam`` splits, or any file carrying camera keys): ``lidar_to_next_cam`` (3, 4),
  ``next_cam_intrinstic`` (3, 3; the correct spelling is accepted too), ``cam_mask`` (N1,),
  ``cam_coords`` (N1, 2) and ``flow``, which here is the *optical* flow at each point's pixel:
  (du, dv, valid) or (du, dv). It becomes the paper's static probability
  ``s = exp(-alpha * ||(du, dv)||)`` with validity ``valid & cam_mask``.

Anything else raises :class:`SampleError` naming the file and the key.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from fedrsu.data.optical_flow import DEFAULT_ALPHA, static_probability
from fedrsu.data.pairs import ScenePair
from fedrsu.data.rsusf.safe_npy import load_sample_dict

CAMERA_KEYS = ("lidar_to_next_cam", "cam_mask", "cam_coords")
INTRINSICS_KEYS = ("next_cam_intrinstic", "next_cam_intrinsic")
EVAL_SPLITS = ("val", "test")


class SampleError(ValueError):
    def __init__(self, path: str | Path, message: str, key: str | None = None):
        self.path, self.key = str(path), key
        self.reason = (f"key '{key}': " if key else "") + message
        super().__init__(f"'{path}' {self.reason}")


def _array(d: dict[str, Any], key: str, path: str) -> np.ndarray:
    value = d[key]
    if not isinstance(value, np.ndarray):
        raise SampleError(path, f"is {type(value).__name__}, expected a numpy array", key)
    if value.dtype == object or not (np.issubdtype(value.dtype, np.number) or value.dtype == np.bool_):
        raise SampleError(path, f"has dtype {value.dtype}, expected numbers", key)
    return value


def _cloud(d: dict[str, Any], key: str, path: str) -> np.ndarray:
    if key not in d:
        raise SampleError(path, "required key is missing", key)
    a = _array(d, key, path)
    if a.ndim != 2 or a.shape[1] < 3:
        raise SampleError(path, f"has shape {a.shape}, expected (N, >=3)", key)
    if a.shape[0] == 0:
        raise SampleError(path, "point cloud is empty", key)
    xyz = a[:, :3].astype(np.float32)
    if not np.isfinite(xyz).all():
        raise SampleError(path, f"contains NaN or infinite coordinates (row {int(np.argmin(np.isfinite(xyz).all(1)))})", key)
    return xyz


def _vectors(d: dict[str, Any], key: str, path: str, n: int, widths: tuple[int, ...]) -> np.ndarray:
    a = _array(d, key, path)
    if a.ndim != 2 or a.shape[0] != n or a.shape[1] not in widths:
        raise SampleError(path, f"has shape {a.shape}, expected ({n}, {' or '.join(map(str, widths))})", key)
    a = a.astype(np.float32)
    if not np.isfinite(a).all():
        raise SampleError(path, "contains NaN or infinite values", key)
    return a


def _mask(d: dict[str, Any], key: str, path: str, n: int) -> np.ndarray:
    """Indices or a boolean mask into a cloud of ``n`` points, as a boolean mask."""
    a = _array(d, key, path)
    if a.dtype == np.bool_:
        if a.shape != (n,):
            raise SampleError(path, f"boolean mask has shape {a.shape}, the cloud has {n} points", key)
        return a.copy()
    if not np.issubdtype(a.dtype, np.integer):
        raise SampleError(path, f"has dtype {a.dtype}, expected integer point indices or a boolean mask", key)
    idx = a.reshape(-1)
    if idx.size and (idx.min() < 0 or idx.max() >= n):
        raise SampleError(path, f"index {int(idx.max() if idx.max() >= n else idx.min())} out of range for {n} points", key)
    mask = np.zeros(n, bool)
    mask[idx] = True
    return mask


def is_camera_sample(d: dict[str, Any]) -> bool:
    return any(k in d for k in CAMERA_KEYS)


def _camera(d: dict[str, Any], path: str, n1: int, alpha: float) -> tuple[np.ndarray, np.ndarray]:
    for key in (*CAMERA_KEYS, "flow"):
        if key not in d:
            raise SampleError(path, "camera sample lacks this key", key)
    intrinsics = next((k for k in INTRINSICS_KEYS if k in d), None)
    if intrinsics is None:
        raise SampleError(path, "camera sample lacks the intrinsics", INTRINSICS_KEYS[0])
    if _array(d, "lidar_to_next_cam", path).shape not in ((3, 4), (4, 4)):
        raise SampleError(path, f"has shape {d['lidar_to_next_cam'].shape}, expected (3, 4)", "lidar_to_next_cam")
    if _array(d, intrinsics, path).shape != (3, 3):
        raise SampleError(path, f"has shape {d[intrinsics].shape}, expected (3, 3)", intrinsics)
    _vectors(d, "cam_coords", path, n1, (2,))
    cam_mask = _array(d, "cam_mask", path).reshape(-1)
    if cam_mask.shape != (n1,):
        raise SampleError(path, f"has {cam_mask.shape[0]} entries, pc1 has {n1} points", "cam_mask")
    optical = _vectors(d, "flow", path, n1, (2, 3))
    valid = cam_mask.astype(bool)
    if optical.shape[1] == 3:
        valid &= optical[:, 2] > 0.5
    prob = static_probability(optical[:, :2], alpha)
    prob[~valid] = 1.0
    return prob, valid


def parse_sample(path: str | Path, split: str, *, camera: bool, alpha: float = DEFAULT_ALPHA) -> ScenePair:
    """Load (restricted unpickler) and validate one sample of ``split`` (train | val | test).

    ``camera`` says the file comes from a ``*_cam`` split, where camera keys are mandatory.
    """
    path = str(path)
    d = load_sample_dict(path)
    pc1, pc2 = _cloud(d, "pc1", path), _cloud(d, "pc2", path)
    pair = ScenePair(pair_id=Path(path).stem, pc1=pc1, pc2=pc2)
    if camera or is_camera_sample(d):
        pair.static_prob, pair.static_valid = _camera(d, path, len(pc1), alpha)
        if split in EVAL_SPLITS:
            raise SampleError(path, "camera samples carry optical flow in 'flow', not ground truth; "
                                    "evaluation splits need the plain (non-camera) files", "flow")
        return pair
    if split in EVAL_SPLITS:
        if "flow" not in d:
            raise SampleError(path, "evaluation sample without ground-truth flow", "flow")
        pair.flow = _vectors(d, "flow", path, len(pc1), (3,))
        if "mask1_tracks_flow" in d:
            pair.tracked1 = _mask(d, "mask1_tracks_flow", path, len(pc1))
        if "mask2_tracks_flow" in d:
            pair.tracked2 = _mask(d, "mask2_tracks_flow", path, len(pc2))
    return pair  # training splits keep no labels (self-supervised), even where a file has them
