"""LiDAR simulation by ray casting (open3d ``RaycastingScene``), one profile at a time.

Each profile (Table 1) fires ``channels`` beams at fixed elevations across its vertical FOV at
every azimuth step of its horizontal FOV. The beam fan is tilted down by the installation
angle and placed at the installation height; returns beyond the range limit and a share of
dropped rays are removed, and Gaussian range noise with the profile's range accuracy is added
along each ray (so a point keeps its beam's exact direction). Ground points are then removed
by a height threshold, as in RSU-SF (paper Sec. IV-A), and at most ``max_points`` points are kept:
a sequence is thinned to one fixed subset of rays (:func:`ray_subset`), so its frames stay
consistent, as a fixed sensor's sweeps are.

Coordinates: the *stored frame* of a sensor has its origin on the ground below the sensor, x
along the horizontal boresight, z up (gravity aligned, like DAIR-V2X's virtual-LiDAR frame).
The sensor itself sits at (0, 0, height) in it, pitched down by the installation angle.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from fedrsu.data.sim.geometry import rot_y, rot_z, rotate, se3
from fedrsu.data.sim.profiles import LidarSpec, Mount
from fedrsu.data.sim.scene import FrameScene

GROUND_THRESHOLD = 0.3  # m above the ground plane; lower returns count as ground and are removed


@lru_cache(maxsize=64)
def beam_directions(spec: LidarSpec) -> np.ndarray:
    """Unit ray directions in the sensor frame (x forward, y left, z up): (channels * azimuths, 3)."""
    el = np.deg2rad(spec.elevations_deg())[:, None]
    az = np.deg2rad(spec.azimuths_deg())[None, :]
    d = np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), -1)
    return d.reshape(-1, 3).astype(np.float32)


def stored_from_sensor(mount: Mount) -> np.ndarray:
    """The sensor pose in its stored frame: raised by the height, pitched down by the angle."""
    return se3(rot_y(np.deg2rad(mount.pitch_deg)), np.array([0.0, 0.0, mount.height_m]))


def world_from_stored(x: float, y: float, yaw: float) -> np.ndarray:
    return se3(rot_z(yaw), np.array([x, y, 0.0]))


def sweep_rays(spec: LidarSpec, world_from_sensor: np.ndarray) -> np.ndarray:
    """(n, 6) float32 world rays (origin, unit direction) of one sweep."""
    d = rotate(beam_directions(spec), world_from_sensor[:3, :3])
    rays = np.empty((len(d), 6), np.float32)
    rays[:, :3] = world_from_sensor[:3, 3]
    rays[:, 3:] = d
    return rays


def object_distances(scene: FrameScene, rays: np.ndarray, threads: int = 1, base: np.ndarray | None = None,
                     candidates: np.ndarray | None = None) -> np.ndarray:
    """(n,) distance to each ray's first non-ground hit, inf where the ground or nothing comes first.

    With ``base`` (the same rays' distances in the static world alone) only the ``candidates``
    (every ray that can reach an actor, :mod:`fedrsu.data.sim.visibility`) are cast again.
    """
    if base is None:
        idx, t, _ = scene.cast_objects(rays, threads)
        out = np.full(len(rays), np.inf, np.float32)
        out[idx] = t
        return out
    out = base.copy()
    if not len(candidates):
        return out
    out[candidates] = np.inf
    idx, t, _ = scene.cast_objects(rays[candidates], threads)
    out[candidates[idx]] = t
    return out


def scan(scene: FrameScene, rays: np.ndarray, spec: LidarSpec, rng: np.random.Generator, threads: int = 1,
         distances: np.ndarray | None = None, with_rays: bool = False, dropped: np.ndarray | None = None
         ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """World-frame returns (n, 3) of one sweep, ground returns excluded (and with ``with_rays``
    the index of each return's ray in ``rays``).

    ``dropped`` (n_rays,) marks the rays without a return; without it each ray is dropped with
    the profile's probability. A sequence passes one mask for all its frames
    (:func:`dropped_rays`): the surfaces that return nothing (dark or specular) stay the same.

    Returns from the ground plane never clear :data:`GROUND_THRESHOLD` (their height error is
    the range noise times the beam's sine, a few cm), so they are dropped before noise is drawn;
    low returns from objects (wheels, feet) are removed by the threshold in :func:`remove_ground`.
    ``distances`` may hold :func:`object_distances` of ``rays`` already.
    """
    if distances is None:
        distances = object_distances(scene, rays, threads)
    idx = np.nonzero(np.isfinite(distances))[0]
    t = distances[idx]
    returned = rng.random(len(idx)) >= spec.dropout if dropped is None else ~dropped[idx]
    keep = (t <= spec.range_m) & returned
    idx = idx[keep]
    t = t[keep] + rng.normal(0.0, spec.range_accuracy_m, len(idx)).astype(np.float32)
    points = rays[idx, :3] + t[:, None] * rays[idx, 3:]
    return (points, idx) if with_rays else points


def dropped_rays(spec: LidarSpec, n_rays: int, rng: np.random.Generator) -> np.ndarray:
    """(n_rays,) mask of rays that return nothing, each with the profile's dropout probability."""
    return rng.random(n_rays) < spec.dropout


def remove_ground(points: np.ndarray) -> np.ndarray:
    """Mask of points above the ground height threshold (paper Sec. IV-A); world or stored frame."""
    return points[:, 2] > GROUND_THRESHOLD


def ray_subset(n_rays: int, returns: int, max_points: int, rng: np.random.Generator,
               headroom: float = 0.9) -> np.ndarray:
    """(n_rays,) mask of a fixed subset of a sweep's rays expected to give ``headroom * max_points``
    of ``returns`` returns; every ray when they all fit.

    A sequence keeps one subset for all its frames, so a static surface is hit by the same rays
    in every frame, as consecutive sweeps of a fixed sensor are; drawing ``max_points`` of the
    returns independently per frame would put a static point of one frame 10-50 cm from the
    nearest point of the next. :func:`bound` still trims a frame whose traffic exceeds the headroom.
    """
    mask = np.ones(n_rays, bool)
    if returns > max_points:
        keep = int(np.ceil(n_rays * headroom * max_points / returns))
        mask[:] = False
        mask[rng.choice(n_rays, min(n_rays, keep), replace=False)] = True
    return mask


def bound(n: int, max_points: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of at most ``max_points`` of ``n`` points, uniformly at random, in scan order."""
    if n <= max_points:
        return np.arange(n)
    return np.sort(rng.choice(n, max_points, replace=False))
