"""Which rays of a fixed sensor can reach an actor in a frame (exact culling for re-casting).

A fixed RSU sees the same static world in every frame, so its rays' static hits are computed
once (``lidar.object_distances`` / ``camera.shade`` with no actors); per frame only the rays
that can touch an actor are cast again. Each actor's mesh lies inside its (slightly enlarged)
box; the rays returned include every ray that passes through any such box, so the result equals
a full cast exactly (tested), at a fraction of the rays.
"""
from __future__ import annotations

import numpy as np

from fedrsu.data.sim.camera import PinholeCamera
from fedrsu.data.sim.geometry import apply, inverse
from fedrsu.data.sim.profiles import LidarSpec
from fedrsu.data.sim.traffic import Track


_UNIT_CORNERS = np.array([[sx, sy, sz] for sx in (-0.5, 0.5) for sy in (-0.5, 0.5) for sz in (-0.5, 0.5)])


def _corners(tracks: list[Track], k: int, frame_from_world: np.ndarray) -> np.ndarray:
    """(A, 8, 3) corners of every actor's box (slightly enlarged) in the sensor or camera frame."""
    out = []
    for t in tracks:
        local = _UNIT_CORNERS * (np.asarray(t.size) + 0.1)
        out.append(apply(frame_from_world @ t.pose(k), local))
    return np.array(out).reshape(-1, 8, 3)


def lidar_candidates(spec: LidarSpec, world_from_sensor: np.ndarray, tracks: list[Track], k: int) -> np.ndarray:
    """Flat indices (beam-major, as ``lidar.beam_directions``) of rays that may hit an actor.

    Per box (convex, the mesh inside it): its azimuth range is that of its corners; its elevation
    lies within atan2 of the corners' height range over the horizontal distances
    [centre distance - horizontal radius, farthest corner].
    """
    el = spec.elevations_deg()
    az = spec.azimuths_deg()
    step = (az[-1] - az[0]) / (len(az) - 1)
    full_circle = spec.hfov_deg >= 360.0
    grid = np.zeros((len(el), len(az)), bool)
    for box in _corners(tracks, k, inverse(world_from_sensor)):
        centre_xy = box[:, :2].mean(axis=0)
        dist = np.hypot(box[:, 0], box[:, 1])
        radius = np.hypot(*(box[:, :2] - centre_xy).T).max()
        near, far = np.hypot(*centre_xy) - radius, dist.max()
        if near <= 0.05:  # the box reaches over the sensor: every ray
            return np.arange(grid.size)
        z_lo, z_hi = box[:, 2].min(), box[:, 2].max()
        lo = np.degrees(min(np.arctan2(z_lo, near), np.arctan2(z_lo, far)))
        hi = np.degrees(max(np.arctan2(z_hi, near), np.arctan2(z_hi, far)))
        e0, e1 = max(np.searchsorted(el, lo) - 1, 0), min(np.searchsorted(el, hi) + 1, len(el))
        if e0 >= e1:
            continue
        azimuths = np.degrees(np.arctan2(box[:, 1], box[:, 0]))
        centre = np.degrees(np.arctan2(centre_xy[1], centre_xy[0]))
        rel = (azimuths - centre + 180.0) % 360.0 - 180.0  # unwrapped around the box's own bearing
        a0 = int(np.floor((centre + rel.min() - az[0]) / step)) - 1
        a1 = int(np.ceil((centre + rel.max() - az[0]) / step)) + 1
        if full_circle:
            grid[e0:e1, np.arange(a0, a1 + 1) % len(az)] = True
        elif a1 >= 0 and a0 < len(az):
            grid[e0:e1, max(a0, 0):min(a1 + 1, len(az))] = True
    return np.nonzero(grid.reshape(-1))[0]


def camera_candidates(camera: PinholeCamera, world_from_stored: np.ndarray, tracks: list[Track], k: int) -> np.ndarray:
    """Flat pixel indices that may show an actor."""
    grid = np.zeros((camera.height, camera.width), bool)
    cam_from_world = camera.cam_from_stored @ inverse(world_from_stored)
    for box in _corners(tracks, k, cam_from_world):
        if box[:, 2].max() <= 0:  # entirely behind the camera
            continue
        if box[:, 2].min() <= 1e-3:  # reaches the camera plane: any pixel
            return np.arange(grid.size)
        # a convex box in front of the camera projects inside the hull of its projected corners
        uv = (box @ camera.intrinsics.T)[:, :2] / box[:, 2:3]
        c0, c1 = max(int(np.floor(uv[:, 0].min())) - 1, 0), min(int(np.ceil(uv[:, 0].max())) + 2, camera.width)
        r0, r1 = max(int(np.floor(uv[:, 1].min())) - 1, 0), min(int(np.ceil(uv[:, 1].max())) + 2, camera.height)
        if c0 < c1 and r0 < r1:
            grid[r0:r1, c0:c1] = True
    return np.nonzero(grid.reshape(-1))[0]
