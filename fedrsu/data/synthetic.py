"""A first synthetic RSU-SF source: rigid moving boxes in a static scene.

Each client gets its own point density, traffic speed and traffic density (derived from
its RSU-SF profile), so clients are heterogeneous the way the paper's Fig. 5 shows.
Frames are 0.1 s apart (10 Hz, paper Sec. IV-A); ground is removed; ground-truth flow is
the rigid motion of each box applied to its points and zero for static points.

Interface kept stable for the faithful generator: ``synthesize_pairs(client_id, split,
n_pairs, seed=..., size=...) -> list[ScenePair]`` and :data:`SIZES`.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from fedrsu.data.catalog import client_info
from fedrsu.data.pairs import ScenePair

DT = 0.1  # seconds between frames (10 Hz)
CLASS_NAMES = ("static", "car", "cyclist", "pedestrian")


@dataclass(frozen=True)
class SizePreset:
    train_pairs: int
    test_pairs: int
    max_points: int  # upper bound of stored points per frame


SIZES: dict[str, SizePreset] = {
    "smoke": SizePreset(train_pairs=6, test_pairs=3, max_points=2048),
    "small": SizePreset(train_pairs=24, test_pairs=8, max_points=4096),
    "default": SizePreset(train_pairs=200, test_pairs=40, max_points=8192),
}


def stable_seed(*parts: object) -> int:
    """A seed derived from arbitrary parts, identical across processes and runs."""
    digest = hashlib.sha256("/".join(map(str, parts)).encode()).digest()
    return int.from_bytes(digest[:8], "little")


@dataclass(frozen=True)
class _Traffic:
    density: float  # fraction of max_points the sensor returns
    actors: int
    speed: float  # m/s scale of cars
    ego_speed: float  # vehicle clients move


def _traffic(client_id: str) -> _Traffic:
    info = client_info(client_id)
    rng = np.random.default_rng(stable_seed("traffic", client_id))
    if info.scenario == "busy_intersection":
        return _Traffic(density=rng.uniform(0.6, 1.0), actors=int(rng.integers(10, 16)), speed=rng.uniform(6, 10), ego_speed=0.0)
    if info.scenario == "campus_roadside":
        return _Traffic(density=rng.uniform(0.3, 0.5), actors=int(rng.integers(3, 7)), speed=rng.uniform(2, 4), ego_speed=0.0)
    ego = rng.uniform(4, 8) if info.vehicle else 0.0
    return _Traffic(density=rng.uniform(0.4, 0.8), actors=int(rng.integers(6, 11)), speed=rng.uniform(5, 9), ego_speed=ego)


_CLASS_SIZES = {1: (4.5, 1.9, 1.6), 2: (1.8, 0.6, 1.7), 3: (0.6, 0.6, 1.75)}
_CLASS_SPEED = {1: 1.0, 2: 0.5, 3: 0.15}


def _box_surface(rng: np.random.Generator, n: int, size: tuple[float, float, float]) -> np.ndarray:
    """``n`` points on the side and top faces of an axis-aligned box centred at 0."""
    l, w, h = size
    face = rng.integers(0, 5, n)
    u, v = rng.uniform(-0.5, 0.5, n), rng.uniform(0, 1, n)
    pts = np.empty((n, 3))
    for f, (ax, sign) in enumerate([(0, 1), (0, -1), (1, 1), (1, -1), (2, 1)]):
        m = face == f
        if ax == 0:
            pts[m] = np.stack([np.full(m.sum(), sign * l / 2), u[m] * w, v[m] * h], 1)
        elif ax == 1:
            pts[m] = np.stack([u[m] * l, np.full(m.sum(), sign * w / 2), v[m] * h], 1)
        else:
            pts[m] = np.stack([u[m] * l, rng.uniform(-0.5, 0.5, m.sum()) * w, np.full(m.sum(), h)], 1)
    return pts


def _yaw(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _frame_pair(rng: np.random.Generator, client_id: str, max_points: int, pair_id: str) -> ScenePair:
    traffic = _traffic(client_id)
    n_total = max(64, int(max_points * traffic.density * rng.uniform(0.85, 1.0)))
    n_static = int(n_total * 0.55)
    # static structure: buildings and poles on a 60 m scene, ground removed
    buildings = [(rng.uniform(-30, 30, 2), rng.uniform(4, 15, 3)) for _ in range(6)]
    static1 = []
    per_building = n_static // len(buildings)
    for centre, (l, w, h) in buildings:
        pts = _box_surface(rng, per_building, (l, w, h))
        static1.append(pts + np.array([centre[0], centre[1], 0.0]))
    static_pts = np.concatenate(static1)
    # moving actors
    n_dyn = n_total - len(static_pts)
    classes = rng.choice([1, 2, 3], size=traffic.actors, p=[0.6, 0.2, 0.2])
    per_actor = max(8, n_dyn // max(1, traffic.actors))
    pcs1, pcs2, flows, labels = [static_pts], [], [np.zeros_like(static_pts)], [np.zeros(len(static_pts), np.int8)]
    actor_pts2 = []
    for cls in classes:
        size = _CLASS_SIZES[int(cls)]
        local = _box_surface(rng, per_actor, size)
        pos = np.array([*rng.uniform(-25, 25, 2), 0.0])
        heading = rng.uniform(-np.pi, np.pi)
        speed = traffic.speed * _CLASS_SPEED[int(cls)] * rng.uniform(0.0, 1.3)
        yaw_rate = rng.normal(0, 0.3)
        r1 = _yaw(heading)
        r2 = _yaw(heading + yaw_rate * DT)
        pos2 = pos + r1 @ np.array([speed * DT, 0.0, 0.0])
        p1 = local @ r1.T + pos
        p1_moved = local @ r2.T + pos2  # the same surface points one frame later
        pcs1.append(p1)
        flows.append(p1_moved - p1)
        labels.append(np.full(len(p1), cls, np.int8))
        # frame 2 samples the moved surface independently (no point correspondence)
        actor_pts2.append(_box_surface(rng, per_actor, size) @ r2.T + pos2)
    pc1 = np.concatenate(pcs1)
    flow = np.concatenate(flows)
    lab = np.concatenate(labels)
    static2 = np.concatenate([_box_surface(rng, per_building, (l, w, h)) + np.array([c[0], c[1], 0.0]) for c, (l, w, h) in buildings])
    pc2 = np.concatenate([static2, *actor_pts2])
    if traffic.ego_speed > 0:  # vehicle client: the sensor moves forward, the world moves back
        ego = np.array([traffic.ego_speed * DT, 0.0, 0.0])
        pc2 = pc2 - ego
        flow = flow - ego
    noise = 0.02
    pc1 = pc1 + rng.normal(0, noise, pc1.shape)
    pc2 = pc2 + rng.normal(0, noise, pc2.shape)
    tracked1 = lab > 0
    tracked2 = np.zeros(len(pc2), bool)
    tracked2[len(static2):] = True
    return ScenePair(
        pair_id=pair_id,
        pc1=pc1.astype(np.float32),
        pc2=pc2.astype(np.float32),
        flow=flow.astype(np.float32),
        tracked1=tracked1,
        tracked2=tracked2,
        labels1=lab,
    )


def _ideal_static_probability(pair: ScenePair, alpha: float = 0.5, pixels_per_metre: float = 20.0) -> tuple[np.ndarray, np.ndarray]:
    """Static probability from the ideal image motion of each point (stand-in for optical flow)."""
    motion_px = np.linalg.norm(pair.flow[:, :2], axis=1) * pixels_per_metre
    valid = np.abs(np.arctan2(pair.pc1[:, 1], pair.pc1[:, 0])) < np.deg2rad(50)  # 100 deg camera FOV
    return np.exp(-alpha * motion_px).astype(np.float32), valid


def synthesize_pairs(client_id: str, split: str, n_pairs: int, *, seed: int = 0, size: str = "smoke") -> list[ScenePair]:
    """Deterministic pairs for one client and split."""
    preset = SIZES[size]
    info = client_info(client_id)
    out = []
    for i in range(n_pairs):
        rng = np.random.default_rng(stable_seed("pair", seed, client_id, split, i))
        pair = _frame_pair(rng, client_id, preset.max_points, pair_id=f"{split}-{i:06d}")
        if info.camera:
            pair.static_prob, pair.static_valid = _ideal_static_probability(pair)
        if split == "train":  # training splits carry no labels (self-supervised)
            pair.flow = pair.tracked1 = pair.tracked2 = pair.labels1 = None
        out.append(pair)
    return out


def splits_for(client_id: str, size: str) -> dict[str, int]:
    """How many pairs each split of this client has (no test split without GT)."""
    preset = SIZES[size]
    splits = {"train": preset.train_pairs}
    if client_info(client_id).has_gt:
        splits["test"] = preset.test_pairs
    return splits
