"""Static worlds of the three RSU-SF scenario types (paper Sec. IV-A and its base-dataset figure).

* ``crossroads`` (DAIR-V2X): two roads of 2-3 lanes per direction crossing at 75-105 deg,
  sidewalks, corner buildings, street lights, traffic-light poles, trees, median guard rails,
  hedges, roadside cabinets, a few parked cars.
* ``busy_intersection`` (LUMPI, IPS300+): the same layout with wider roads (3-4 lanes per
  direction), several sensor poles around one intersection.
* ``campus_roadside`` (Campus): a narrow two-lane road next to buildings, with a pedestrian
  pathway and a parking lot of parked cars.

A world is static structure (one mesh; the ground is the plane z = 0), labelled parked vehicles (static
boxes of class car) and the paths along which traffic moves. Worlds are deterministic per
(world key, data seed); clients of one base dataset that share an intersection (the five
LUMPI sensors, the two IPS300+ units) share a world and differ in where the pole stands.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fedrsu.data.sim.geometry import Box, Mesh, box_mesh, merge_meshes, prism_mesh, rot_z, se3, transform_mesh
from fedrsu.common.seeding import rng_for

LANE_WIDTH = 3.5
SIDEWALK = 3.0
EXTENT = 150.0  # half length of every road (m)

# material ids of static triangles (camera albedo and texture scale, see camera.py)
GROUND, BUILDING, POLE, VEGETATION, VEHICLE = 0, 1, 2, 3, 4

# class ids shared with labels (fedrsu.data.sim.synthetic.CLASS_NAMES)
CAR, CYCLIST, PEDESTRIAN = 1, 2, 3


@dataclass(frozen=True)
class Path:
    """A straight traffic path: agents move along ``heading`` from ``start`` for ``length`` metres."""

    start: tuple[float, float]
    heading: float
    length: float
    kind: str  # lane | bike | sidewalk | crosswalk
    near_junction: float = 0.0  # arc length at which the path passes the junction centre

    def point(self, s: np.ndarray) -> np.ndarray:
        d = np.array([np.cos(self.heading), np.sin(self.heading)])
        return np.asarray(self.start) + np.asarray(s)[..., None] * d


@dataclass(frozen=True)
class Site:
    """Where a sensor pole stands and which way its boresight points."""

    x: float
    y: float
    yaw: float


@dataclass
class World:
    scenario: str
    mesh: Mesh
    materials: np.ndarray  # (T,) material id per triangle
    parked: list[Box]
    paths: list[Path]
    sites: list[Site]
    obstacles: np.ndarray  # (K, 3) x, y, radius of poles, trees and parked cars (traffic avoids them)


def car_mesh(size: tuple[float, float, float]) -> Mesh:
    """Body + cabin, centred at mid-height (wheel clearance lets low rays pass underneath)."""
    l, w, h = size
    body = box_mesh((l, w, 0.45 * h), bottom=-h / 2 + 0.18 * h)
    if l > 6.5:  # bus / truck: one tall body
        return box_mesh((l, w, 0.82 * h), bottom=-h / 2 + 0.18 * h)
    cabin = transform_mesh(box_mesh((0.55 * l, 0.9 * w, 0.37 * h), bottom=-h / 2 + 0.63 * h),
                           se3(np.eye(3), np.array([-0.05 * l, 0.0, 0.0])))
    return merge_meshes([body, cabin])


def cyclist_mesh(size: tuple[float, float, float]) -> Mesh:
    l, w, h = size
    bike = box_mesh((l, 0.15, 0.52 * h), bottom=-h / 2)
    rider = prism_mesh(0.22, 0.48 * h, sides=6, bottom=-h / 2 + 0.52 * h)
    return merge_meshes([bike, rider])


def pedestrian_mesh(size: tuple[float, float, float]) -> Mesh:
    return prism_mesh(size[0] / 2.4, size[2], sides=6, bottom=-size[2] / 2)


ACTOR_MESHES = {CAR: car_mesh, CYCLIST: cyclist_mesh, PEDESTRIAN: pedestrian_mesh}


class _Builder:
    def __init__(self) -> None:
        self.parts: list[Mesh] = []
        self.materials: list[np.ndarray] = []
        self.parked: list[Box] = []
        self.footprints: list[tuple[np.ndarray, float]] = []  # (centre xy, radius) of placed structure
        self.obstacles: list[tuple[float, float, float]] = []
        self._tris = 0

    def add(self, mesh: Mesh, material: int, pose: np.ndarray | None = None) -> slice:
        if pose is not None:
            mesh = transform_mesh(mesh, pose)
        self.parts.append(mesh)
        self.materials.append(np.full(len(mesh[1]), material, np.int8))
        start = self._tris
        self._tris += len(mesh[1])
        return slice(start, self._tris)

    def free(self, xy: np.ndarray, radius: float) -> bool:
        return all(np.hypot(*(xy - c)) > radius + r for c, r in self.footprints)

    def place(self, xy: np.ndarray, radius: float, obstacle: bool = False) -> None:
        self.footprints.append((np.asarray(xy, float), radius))
        if obstacle:
            self.obstacles.append((float(xy[0]), float(xy[1]), float(radius)))

    def park(self, box: Box) -> None:
        self.add(car_mesh(box.size), VEHICLE, se3(rot_z(box.yaw), np.asarray(box.centre)))
        self.parked.append(box)
        self.place(np.asarray(box.centre[:2]), 0.5 * np.hypot(*box.size[:2]), obstacle=True)


@dataclass(frozen=True)
class Road:
    """A straight two-way road through the origin: ``lanes`` per direction plus a parking/bike strip."""

    heading: float
    lanes: int
    lane_width: float = LANE_WIDTH
    strip: float = 2.0

    @property
    def half_width(self) -> float:
        return self.lanes * self.lane_width + self.strip

    def frame(self) -> tuple[np.ndarray, np.ndarray]:
        u = np.array([np.cos(self.heading), np.sin(self.heading)])
        return u, np.array([-u[1], u[0]])  # along, left normal

    def distance(self, xy: np.ndarray) -> np.ndarray:
        return np.abs(np.asarray(xy) @ self.frame()[1])


def _road_paths(road: Road) -> list[Path]:
    """Lanes both ways (driving on the right), a bike path in each strip, sidewalks both sides."""
    u, n = road.frame()
    paths = []
    for direction in (+1, -1):
        h = road.heading if direction > 0 else road.heading + np.pi
        right = -n * direction  # the right-hand side of travel
        start_along = -EXTENT * u * direction
        for k in range(road.lanes):
            off = right * (k + 0.5) * road.lane_width
            paths.append(Path(tuple(start_along + off), h, 2 * EXTENT, "lane", EXTENT))
        if road.strip > 0:
            off = right * (road.lanes * road.lane_width + road.strip / 2)
            paths.append(Path(tuple(start_along + off), h, 2 * EXTENT, "bike", EXTENT))
        for side in (+1, -1):
            off = n * side * (road.half_width + SIDEWALK * (0.3 if direction > 0 else 0.7))
            paths.append(Path(tuple(start_along + off), h, 2 * EXTENT, "sidewalk", EXTENT))
    return paths


def _crosswalks(road: Road, cross: Road) -> list[Path]:
    """Pedestrian crossings over ``road`` on both sides of the junction with ``cross``."""
    u, n = road.frame()
    along = cross.half_width / max(abs(np.sin(cross.heading - road.heading)), 0.3) + 2.0
    out = []
    for side in (+1, -1):
        for direction in (+1, -1):
            start = u * side * along - n * direction * (road.half_width + SIDEWALK / 2)
            out.append(Path(tuple(start), road.heading + np.pi / 2 * direction, 2 * road.half_width + SIDEWALK, "crosswalk"))
    return out


def _buildings(b: _Builder, rng: np.random.Generator, roads: list[Road], count: int,
               setback: tuple[float, float], height: tuple[float, float], near: float) -> None:
    """Boxes clear of every road and sidewalk, within ``near`` m of the junction."""
    placed, tries = 0, 0
    while placed < count and tries < 400:
        tries += 1
        size = (rng.uniform(10, 40), rng.uniform(8, 25), rng.uniform(*height))
        centre = rng.uniform(-near, near, 2)
        yaw = roads[0].heading + rng.choice([0.0, np.pi / 2]) + rng.normal(0, 0.05)
        radius = 0.5 * np.hypot(size[0], size[1])
        clearance = [r.distance(centre) - (r.half_width + SIDEWALK + rng.uniform(*setback)) for r in roads]
        if min(clearance) < radius or not b.free(centre, radius):
            continue
        b.add(box_mesh(size), BUILDING, se3(rot_z(yaw), np.array([*centre, 0.0])))
        b.place(centre, radius)
        placed += 1


def _street_furniture(b: _Builder, rng: np.random.Generator, road: Road, reach: float) -> None:
    """Street lights every 25-35 m on both sidewalks, trees in between."""
    u, n = road.frame()
    for side in (+1, -1):
        s = rng.uniform(-reach, -reach + 20)
        while s < reach:
            xy = u * s + n * side * (road.half_width + 0.5)
            if abs(s) > 12 and b.free(xy, 0.5):
                h = rng.uniform(7.0, 9.0)
                b.add(prism_mesh(0.15, h, sides=6), POLE, se3(np.eye(3), np.array([*xy, 0.0])))
                arm = box_mesh((0.2, 2.0, 0.2), bottom=h - 0.3)
                b.add(arm, POLE, se3(rot_z(road.heading), np.array([*(xy - n * side * 1.0), 0.0])))
                b.place(xy, 0.3, obstacle=True)
            tree_xy = u * (s + rng.uniform(6, 14)) + n * side * (road.half_width + SIDEWALK - 0.7)
            if rng.random() < 0.8 and abs(s) > 15 and b.free(tree_xy, 1.5):
                b.add(prism_mesh(0.18, 2.6, sides=6), VEGETATION, se3(np.eye(3), np.array([*tree_xy, 0.0])))
                crown = prism_mesh(rng.uniform(1.3, 2.2), rng.uniform(2.0, 3.5), sides=8, bottom=2.5)
                b.add(crown, VEGETATION, se3(np.eye(3), np.array([*tree_xy, 0.0])))
                b.place(tree_xy, 0.3, obstacle=True)
            s += rng.uniform(20, 30)


def _roadside_clutter(b: _Builder, rng: np.random.Generator, road: Road, reach: float, clear: float) -> None:
    """Median guard rail (2+ lanes), hedges behind the sidewalks, utility cabinets and signs.

    ``clear`` is the distance from the junction centre that stays open for crossing traffic.
    """
    u, n = road.frame()
    if road.lanes >= 2:
        for side in (+1, -1):
            length = reach - clear
            centre = u * side * (clear + length / 2)
            b.add(box_mesh((length, 0.25, rng.uniform(0.9, 1.2))), POLE, se3(rot_z(road.heading), np.array([*centre, 0.0])))
    for side in (+1, -1):
        s = -reach
        while s < reach:
            length = rng.uniform(6.0, 25.0)
            mid = s + length / 2
            if abs(mid) - length / 2 > clear and rng.random() < 0.7:
                xy = u * mid + n * side * (road.half_width + SIDEWALK + 0.5)
                b.add(box_mesh((length, 0.8, rng.uniform(0.8, 1.6))), VEGETATION, se3(rot_z(road.heading), np.array([*xy, 0.0])))
            s += length + rng.uniform(2.0, 10.0)
        for _ in range(int(rng.integers(2, 6))):
            s = rng.uniform(clear, reach) * rng.choice([-1, 1])
            xy = u * s + n * side * (road.half_width + SIDEWALK - 0.4)
            if b.free(xy, 0.6):
                size = (rng.uniform(0.4, 1.2), rng.uniform(0.3, 0.6), rng.uniform(0.8, 2.2))
                b.add(box_mesh(size), BUILDING, se3(rot_z(road.heading), np.array([*xy, 0.0])))
                b.place(xy, 0.5, obstacle=True)


def _traffic_light_poles(b: _Builder, a: Road, c: Road) -> None:
    na, nc = a.frame()[1], c.frame()[1]
    for sa in (+1, -1):
        for sc in (+1, -1):
            xy = na * sa * (a.half_width + 1.0) + nc * sc * (c.half_width + 1.0)
            b.add(prism_mesh(0.2, 6.5, sides=6), POLE, se3(np.eye(3), np.array([*xy, 0.0])))
            b.add(box_mesh((0.3, 0.3, 1.0), bottom=5.0), POLE, se3(rot_z(a.heading), np.array([*(xy - na * sa * 1.2), 0.0])))
            b.place(xy, 0.3, obstacle=True)


def _parked_along(b: _Builder, rng: np.random.Generator, road: Road, count: int) -> None:
    """Cars parked in the kerb-side strip, away from the junction."""
    u, n = road.frame()
    for _ in range(count * 4):
        if count <= 0 or road.strip <= 0:
            break
        s = rng.uniform(25, 90) * rng.choice([-1, 1])
        xy = u * s + n * rng.choice([-1, 1]) * (road.half_width - road.strip / 2)
        size = (rng.uniform(3.9, 5.0), rng.uniform(1.7, 1.95), rng.uniform(1.4, 1.7))
        if b.free(xy, 2.6):
            b.park(Box((*xy, size[2] / 2), size, road.heading + rng.normal(0, 0.03)))
            count -= 1


def _finish(b: _Builder, scenario: str, paths: list[Path], sites: list[Site]) -> World:
    v, t = merge_meshes(b.parts)
    obstacles = np.array(b.obstacles, dtype=np.float64).reshape(-1, 3)
    return World(scenario, (v, t), np.concatenate(b.materials), b.parked, paths, sites, obstacles)


def _junction_world(rng: np.random.Generator, scenario: str, lanes: tuple[tuple[int, ...], tuple[int, ...]],
                    buildings: int, parked: int, n_sites: int) -> World:
    b = _Builder()
    ha = rng.uniform(-np.pi, np.pi)
    a = Road(ha, int(rng.choice(lanes[0])))
    c = Road(ha + np.deg2rad(rng.uniform(75, 105)), int(rng.choice(lanes[1])))
    _traffic_light_poles(b, a, c)
    _buildings(b, rng, [a, c], buildings, setback=(1.0, 8.0), height=(5.0, 30.0), near=90.0)
    for road, other in ((a, c), (c, a)):
        clear = other.half_width / max(abs(np.sin(other.heading - road.heading)), 0.3) + SIDEWALK + 3.0
        _street_furniture(b, rng, road, reach=100.0)
        _roadside_clutter(b, rng, road, reach=100.0, clear=clear)
        _parked_along(b, rng, road, parked)
    paths = _road_paths(a) + _road_paths(c) + _crosswalks(a, c) + _crosswalks(c, a)
    na, nc = a.frame()[1], c.frame()[1]
    corners = [(sa, sc) for sa in (+1, -1) for sc in (+1, -1)]
    sites = []
    for i in range(n_sites):
        sa, sc = corners[i % 4]
        push = 1.0 + 0.6 * (i // 4) + rng.uniform(0.0, 0.5)
        xy = (na * sa * (a.half_width + 2.0) + nc * sc * (c.half_width + 2.0)) * push
        yaw = np.arctan2(-xy[1], -xy[0]) + rng.normal(0, np.deg2rad(8))
        sites.append(Site(float(xy[0]), float(xy[1]), float(yaw)))
    return _finish(b, scenario, paths, sites)


def _campus_world(rng: np.random.Generator) -> World:
    """A two-lane campus road (along x): buildings at +y, pathway and parking lot at -y."""
    b = _Builder()
    road = Road(0.0, 1, lane_width=rng.uniform(3.2, 4.2), strip=0.0)
    w = road.half_width
    x = -70.0
    while x < 70.0:  # buildings adjacent to the +y sidewalk
        length, depth, height = rng.uniform(15, 35), rng.uniform(10, 20), rng.uniform(8, 20)
        centre = np.array([x + length / 2, w + SIDEWALK + rng.uniform(1.0, 4.0) + depth / 2])
        b.add(box_mesh((length, depth, height)), BUILDING, se3(np.eye(3), np.array([*centre, 0.0])))
        b.place(centre, 0.5 * np.hypot(length, depth))
        x += length + rng.uniform(4, 12)
    _street_furniture(b, rng, road, reach=70.0)
    _roadside_clutter(b, rng, road, reach=70.0, clear=70.0)
    lot_y0 = -(w + SIDEWALK + 2.0)  # parking lot beyond the -y sidewalk: rows of slots, 30-70 % occupied
    occupancy = rng.uniform(0.3, 0.7)
    rows = int(rng.integers(2, 5))
    lot_x0 = rng.uniform(-30, -10)
    for row in range(rows):
        y = lot_y0 - 3.0 - row * 7.5
        for slot in range(int(rng.integers(6, 14))):
            if rng.random() < occupancy:
                size = (rng.uniform(3.9, 4.9), rng.uniform(1.7, 1.95), rng.uniform(1.4, 1.75))
                xs = lot_x0 + slot * 2.8 + rng.normal(0, 0.1)
                b.park(Box((xs, y, size[2] / 2), size, np.pi / 2 + rng.choice([0.0, np.pi]) + rng.normal(0, 0.04)))
    x = -60.0
    while x < 60.0:  # a row of trees between the pathway and the lot
        tree = np.array([x, lot_y0 + 0.2])
        b.add(prism_mesh(0.18, 2.6, sides=6), VEGETATION, se3(np.eye(3), np.array([*tree, 0.0])))
        b.add(prism_mesh(rng.uniform(1.3, 2.0), rng.uniform(2.0, 3.0), sides=8, bottom=2.5), VEGETATION,
              se3(np.eye(3), np.array([*tree, 0.0])))
        b.place(tree, 0.3, obstacle=True)
        x += rng.uniform(7, 14)
    x = -70.0
    while x < 70.0:  # buildings beyond the lot
        length, depth, height = rng.uniform(15, 40), rng.uniform(10, 20), rng.uniform(6, 25)
        centre = np.array([x + length / 2, lot_y0 - 3.0 - rows * 7.5 - rng.uniform(3, 10) - depth / 2])
        b.add(box_mesh((length, depth, height)), BUILDING, se3(np.eye(3), np.array([*centre, 0.0])))
        x += length + rng.uniform(5, 20)
    paths = _road_paths(road)
    paths.append(Path((-EXTENT, lot_y0 + 1.0), 0.0, 2 * EXTENT, "sidewalk"))  # pathway along the lot
    paths.append(Path((EXTENT, lot_y0 + 1.8), np.pi, 2 * EXTENT, "sidewalk"))
    paths += [Path((float(xc), -(w + SIDEWALK)), np.pi / 2, 2 * (w + SIDEWALK), "crosswalk") for xc in rng.uniform(-15, 15, 2)]
    sites = [Site(float(rng.uniform(-5, 5)), float(w + SIDEWALK - 0.5), float(-np.pi / 2 + rng.normal(0, np.deg2rad(15))))]
    return _finish(b, "campus_roadside", paths, sites)


_WORLDS: dict[tuple[str, int], World] = {}


def world_key(client_id: str) -> str:
    """Clients standing at the same intersection share a world key."""
    dataset, name = client_id.split("/")
    if dataset in ("lumpi", "ips300"):
        return dataset
    if dataset == "vehicle":
        return f"dair_v2x/{name}"  # a DAIR-V2X vehicle drives through its RSU's intersection
    return client_id


def build_world(key: str, seed: int) -> World:
    """The (cached) static world of ``key`` for data seed ``seed``."""
    cached = _WORLDS.get((key, seed))
    if cached is not None:
        return cached
    rng = rng_for("world", seed, key)
    if key == "lumpi":
        world = _junction_world(rng, "busy_intersection", ((3, 4), (2, 3)), buildings=10, parked=1, n_sites=5)
    elif key == "ips300":
        world = _junction_world(rng, "busy_intersection", ((3, 4), (3, 4)), buildings=8, parked=1, n_sites=2)
    elif key.startswith("campus/"):
        world = _campus_world(rng)
    elif key.startswith("dair_v2x/"):
        world = _junction_world(rng, "crossroads", ((2, 3), (1, 2, 3)), buildings=12, parked=3, n_sites=1)
    else:
        raise ValueError(f"no world for key '{key}'")
    if len(_WORLDS) >= 16:  # bounded: a population's clients each have a world seed of their own
        _WORLDS.clear()
    _WORLDS[(key, seed)] = world
    return world


def site_index(client_id: str) -> int:
    dataset, name = client_id.split("/")
    if dataset == "lumpi":
        return int(name.removeprefix("client"))
    if dataset == "ips300":
        return int(name.removeprefix("PC")) - 1
    return 0
