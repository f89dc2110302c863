"""Moving rigid actors tracked as 3D boxes over 10 Hz frames (paper Sec. IV-A).

Cars, cyclists and pedestrians spawn along the world's paths with a class- and scenario-
dependent density (gap process with a minimum headway), speed and turning share; each
moves as a kinematic unicycle (constant speed and yaw rate over a sequence, closed form).
Each client scales its scenario's densities and speeds by a fixed factor, so the seven
DAIR-V2X crossroads differ in traffic as well as layout (paper Sec. IV-B, client-level heterogeneity).
Actors whose footprints would ever overlap an accepted actor or a pole/tree/parked car are
dropped, so every LiDAR return lies in at most one box and box-derived flow is unambiguous.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fedrsu.data.sim.geometry import Box, rot_z, se3
from fedrsu.data.sim.world import CAR, CYCLIST, PEDESTRIAN, World
from fedrsu.common.seeding import rng_for

DT = 0.1  # s between frames (10 Hz, paper Sec. IV-A)


@dataclass(frozen=True)
class TrafficMix:
    """Per scenario: densities per 100 m of path, speed ranges in m/s."""

    cars: float
    car_speed: tuple[float, float]
    stopped_lanes: float  # share of lanes whose queue waits at a red light
    turning: float  # share of moving cars near the junction that turn
    cyclists: float
    cyclist_speed: tuple[float, float]
    pedestrians: float
    pedestrian_speed: tuple[float, float]
    crossing: float  # expected pedestrians per crosswalk


MIXES = {
    "crossroads": TrafficMix(2.2, (6.0, 13.0), 0.25, 0.3, 0.5, (3.0, 6.0), 2.0, (0.8, 1.6), 0.8),
    "busy_intersection": TrafficMix(4.5, (4.0, 11.0), 0.35, 0.3, 1.2, (3.0, 6.0), 4.0, (0.8, 1.6), 2.0),
    "campus_roadside": TrafficMix(0.6, (2.5, 7.0), 0.2, 0.0, 1.2, (2.5, 5.5), 3.0, (0.6, 1.5), 0.6),
}
MIN_GAP = {CAR: 7.0, CYCLIST: 4.0, PEDESTRIAN: 1.5}


@dataclass
class Track:
    """One tracked object: a box of fixed ``size`` with a centre and yaw per frame."""

    track_id: int
    cls: int
    size: tuple[float, float, float]
    centres: np.ndarray  # (F, 3), z = h/2
    yaws: np.ndarray  # (F,)
    albedo: float

    def box(self, k: int) -> Box:
        return Box(tuple(self.centres[k]), self.size, float(self.yaws[k]))

    def pose(self, k: int) -> np.ndarray:
        return se3(rot_z(self.yaws[k]), self.centres[k])


@dataclass(frozen=True)
class Region:
    """Where actors matter: within ``radius`` of the sensor and (for sector sensors) its view."""

    x: float
    y: float
    yaw: float
    radius: float
    half_fov: float  # rad; >= pi means all around

    def contains(self, xy: np.ndarray) -> np.ndarray:
        d = xy - np.array([self.x, self.y])
        inside = np.hypot(d[..., 0], d[..., 1]) <= self.radius
        if self.half_fov < np.pi:
            bearing = np.angle(np.exp(1j * (np.arctan2(d[..., 1], d[..., 0]) - self.yaw)))
            inside &= np.abs(bearing) <= self.half_fov
        return inside


def client_traffic_factors(client_id: str) -> tuple[float, float]:
    """(density factor, speed factor) of one client, fixed for the client across seeds."""
    rng = rng_for("traffic", client_id)
    return float(rng.uniform(0.6, 1.4)), float(rng.uniform(0.8, 1.2))


def unicycle(x0: np.ndarray, heading: float, speed: float, yaw_rate: float, n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form constant speed / yaw-rate motion sampled at 10 Hz: (F, 2) positions, (F,) yaws."""
    t = np.arange(n_frames) * DT
    yaw = heading + yaw_rate * t
    if abs(yaw_rate) < 1e-9:
        xy = x0 + speed * t[:, None] * np.array([np.cos(heading), np.sin(heading)])
    else:
        r = speed / yaw_rate
        xy = x0 + r * np.stack([np.sin(yaw) - np.sin(heading), np.cos(heading) - np.cos(yaw)], 1)
    return xy, yaw


def _size(rng: np.random.Generator, cls: int) -> tuple[float, float, float]:
    if cls == CAR:
        if rng.random() < 0.1:  # bus / truck
            return (rng.uniform(7.0, 12.0), rng.uniform(2.3, 2.6), rng.uniform(2.8, 3.4))
        return (rng.uniform(3.8, 5.2), rng.uniform(1.7, 2.0), rng.uniform(1.4, 1.8))
    if cls == CYCLIST:
        return (rng.uniform(1.6, 1.9), 0.6, rng.uniform(1.6, 1.8))
    d = rng.uniform(0.5, 0.7)
    return (d, d, rng.uniform(1.55, 1.9))


def _circles(xy: np.ndarray, yaw: np.ndarray, size: tuple[float, float, float]) -> np.ndarray:
    """Footprint as 3 circles along the length: (F, 3, 3) of (x, y, r)."""
    l, w, _ = size
    offsets = np.array([-1.0, 0.0, 1.0]) * max(0.0, l / 2 - w / 2)
    d = np.stack([np.cos(yaw), np.sin(yaw)], -1)
    centres = xy[:, None, :] + offsets[None, :, None] * d[:, None, :]
    r = np.full(centres.shape[:2] + (1,), w / 2 + 0.15)
    return np.concatenate([centres, r], -1)


class _Occupancy:
    """Accepted footprints over all frames; rejects candidates that would overlap any of them."""

    def __init__(self, n_frames: int, obstacles: np.ndarray):
        self.static = obstacles.reshape(-1, 3)
        self.moving = np.zeros((n_frames, 0, 3))

    def reserve(self, circles: np.ndarray) -> None:
        self.moving = np.concatenate([self.moving, circles], axis=1)

    def accept(self, circles: np.ndarray) -> bool:
        c = circles  # (F, 3, 3)
        if len(self.static):
            d = np.linalg.norm(c[:, :, None, :2] - self.static[None, None, :, :2], axis=-1)
            if np.any(d < c[:, :, None, 2] + self.static[None, None, :, 2]):
                return False
        if self.moving.shape[1]:
            d = np.linalg.norm(c[:, :, None, :2] - self.moving[:, None, :, :2], axis=-1)
            if np.any(d < c[:, :, None, 2] + self.moving[:, None, :, 2]):
                return False
        self.reserve(c)
        return True


def _positions(rng: np.random.Generator, length: float, per_100m: float, min_gap: float) -> np.ndarray:
    if per_100m <= 0:
        return np.zeros(0)
    mean = max(100.0 / per_100m - min_gap, 0.5)
    gaps = min_gap + rng.exponential(mean, size=int(length / min_gap) + 2)
    s = rng.uniform(0, mean + min_gap) + np.concatenate([[0.0], np.cumsum(gaps)])
    return s[s < length]


def _candidates(rng: np.random.Generator, world: World, mix: TrafficMix, density: float,
                speed: float) -> list[tuple[int, np.ndarray, float, float, float]]:
    """(class, start xy, heading, speed, yaw rate) of every actor that could appear."""
    out = []
    has_bike_paths = any(p.kind == "bike" for p in world.paths)
    for path in world.paths:
        kinds: list[tuple[int, float, tuple[float, float], float]] = []  # class, density, speed range, lateral offset
        if path.kind == "lane":
            kinds.append((CAR, mix.cars, mix.car_speed, 0.0))
            if not has_bike_paths:
                kinds.append((CYCLIST, mix.cyclists / 2, mix.cyclist_speed, 1.0))
        elif path.kind == "bike":
            kinds.append((CYCLIST, mix.cyclists, mix.cyclist_speed, 0.0))
        elif path.kind == "sidewalk":
            kinds.append((PEDESTRIAN, mix.pedestrians, mix.pedestrian_speed, 0.0))
        for cls, per_100m, (v_lo, v_hi), lateral in kinds:
            lane_speed = rng.uniform(v_lo, v_hi) * speed
            if cls == CAR and rng.random() < mix.stopped_lanes:
                lane_speed = 0.0
            normal = np.array([np.sin(path.heading), -np.cos(path.heading)])  # to the right
            for s in _positions(rng, path.length, per_100m * density, MIN_GAP[cls]):
                v = lane_speed * rng.uniform(0.92, 1.08)
                if cls == PEDESTRIAN:
                    v = 0.0 if rng.random() < 0.2 else rng.uniform(v_lo, v_hi)
                jitter = rng.normal(0, 0.15 if cls == CAR else 0.3)
                xy = path.point(s) + normal * (lateral + jitter)
                yaw_rate = 0.0
                if cls == CAR and v > 0 and abs(s - path.near_junction) < 30 and rng.random() < mix.turning:
                    yaw_rate = rng.choice([-1, 1]) * v / rng.uniform(8.0, 18.0)
                out.append((cls, xy, path.heading + rng.normal(0, 0.02), v, yaw_rate))
    for path in world.paths:
        if path.kind == "crosswalk":
            for _ in range(rng.poisson(mix.crossing * density)):
                xy = path.point(rng.uniform(0, path.length))
                out.append((PEDESTRIAN, xy, path.heading, rng.uniform(*mix.pedestrian_speed), 0.0))
    return out


def simulate_traffic(rng: np.random.Generator, world: World, client_id: str, region: Region, n_frames: int,
                     reserved: list[np.ndarray] | None = None) -> list[Track]:
    """Tracks of every actor that passes through ``region`` during ``n_frames`` frames.

    ``reserved`` are footprints (F, 3, 3) that must stay free (the ego vehicle of a vehicle client).
    """
    mix = MIXES[world.scenario]
    density, speed = client_traffic_factors(client_id)
    occupancy = _Occupancy(n_frames, world.obstacles)
    for circles in reserved or []:
        occupancy.reserve(circles)
    cands = _candidates(rng, world, mix, density, speed)
    order = sorted(range(len(cands)), key=lambda i: cands[i][0])  # cars claim space first
    tracks: list[Track] = []
    for i in order:
        cls, xy0, heading, v, yaw_rate = cands[i]
        xy, yaw = unicycle(xy0, heading, v, yaw_rate, n_frames)
        if not region.contains(xy).any():
            continue
        size = _size(rng, cls)
        if not occupancy.accept(_circles(xy, yaw, size)):
            continue
        centres = np.column_stack([xy, np.full(n_frames, size[2] / 2)])
        tracks.append(Track(len(tracks), cls, size, centres, yaw, float(rng.uniform(0.15, 0.9))))
    return tracks


def ego_trajectory(rng: np.random.Generator, world: World, n_frames: int) -> tuple[np.ndarray, np.ndarray, float]:
    """A vehicle client's own motion: an inbound lane, 10-60 m before the junction, 0-12 m/s."""
    lanes = [p for p in world.paths if p.kind == "lane"]
    path = lanes[int(rng.integers(len(lanes)))]
    s = path.near_junction - rng.uniform(10.0, 60.0)
    v = 0.0 if rng.random() < 0.15 else rng.uniform(3.0, 12.0)
    xy, yaw = unicycle(path.point(s), path.heading, v, 0.0, n_frames)
    return xy, yaw, v


def ego_footprint(xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    return _circles(xy, yaw, (4.8, 1.9, 1.6))
