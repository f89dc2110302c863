"""The synthetic RSU-SF: the 21 clients of the paper's Table 1, simulated end to end.

Per client: its scenario's static world (``world.py``) and sensor pole, traffic tracked as 3D
boxes over 10 Hz frames (``traffic.py``), LiDAR sweeps by ray casting with the client's
Table 1 profile (``lidar.py``), and on image clients two rendered camera frames per pair with
DIS optical flow turned into the paper's static probability (``camera.py``,
:mod:`fedrsu.data.optical_flow`). Pairs are consecutive frames of short sequences (one traffic
draw per sequence, ``PAIRS_PER_SEQUENCE`` pairs each), so like RSU-SF a frame is pc2 of one
pair and pc1 of the next.

Ground truth follows RSU-SF's label generation (paper Sec. IV-A; reference
``data_prepare/data_utils.py``): every pc1 point inside a tracked box enlarged by 20 % moves
with that box's rigid motion between the frames, every other point is static (zero flow for
an RSU; for a vehicle client the ego motion, since points live in the moving sensor frame);
``tracked1``/``tracked2`` mark the points inside boxes of frame 1/2. Training splits carry no
labels (self-supervised) and, on image clients, the static probability; evaluation splits carry
flow, tracked masks and per-point classes.
Everything is deterministic per (data seed, client, split, pair index).
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Callable

import numpy as np

from fedrsu.catalog import client_info
from fedrsu.data.optical_flow import DEFAULT_ALPHA, dis_flow
from fedrsu.data.pairs import ScenePair
from fedrsu.data.sim import lidar, visibility
from fedrsu.data.sim.camera import PinholeCamera, camera_for, point_static_probability, render, shade
from fedrsu.data.sim.geometry import Box, apply, inverse, points_in_boxes
from fedrsu.data.sim.profiles import SensorProfile, sensor_profile, virtual_profile
from fedrsu.data.sim.scene import ActorMeshes, FrameScene, build_frame_scene
from fedrsu.data.sim.traffic import DT, Region, Track, ego_footprint, ego_trajectory, simulate_traffic
from fedrsu.data.sim.world import CAR, World, build_world, site_index, world_key
from fedrsu.common.seeding import rng_for, stable_seed

__all__ = ["CLASS_NAMES", "DT", "SIZES", "SizePreset", "box_flow", "splits_for", "stable_seed", "synthesize_pairs"]

CLASS_NAMES = ("static", "car", "cyclist", "pedestrian")
BOX_MARGIN = 0.2  # boxes are enlarged by 20 % before collecting their points (reference margin=0.2)
PAIRS_PER_SEQUENCE = 10
ACTOR_RADIUS = 80.0  # m around the sensor within which traffic is simulated


@dataclass(frozen=True)
class SizePreset:
    train_pairs: int
    test_pairs: int
    max_points: int  # upper bound of stored points per frame
    camera_scale: float = 0.25  # optical flow resolution relative to Table 1's 1920x1280
    paper_counts: bool = False  # use each client's RSU-SF sample counts instead of the two numbers above
    azimuth_decimation: int = 1  # fire every n-th azimuth (smoke only: fewer rays, same beams and FOV)


SIZES: dict[str, SizePreset] = {
    "smoke": SizePreset(train_pairs=6, test_pairs=3, max_points=2048, camera_scale=0.125, azimuth_decimation=2),
    "small": SizePreset(train_pairs=24, test_pairs=8, max_points=4096),
    "default": SizePreset(train_pairs=200, test_pairs=40, max_points=8192),
    "paper": SizePreset(train_pairs=0, test_pairs=0, max_points=16384, camera_scale=1.0, paper_counts=True),
}


def size_preset(size: str) -> SizePreset:
    try:
        return SIZES[size]
    except KeyError:
        raise KeyError(f"unknown synthetic size '{size}'; known: {', '.join(SIZES)}") from None


def splits_for(client_id: str, size: str) -> dict[str, int]:
    """How many pairs each split of this client has (no test split without GT)."""
    preset = size_preset(size)
    profile = sensor_profile(client_id)
    train, test = (profile.paper_train_pairs, profile.paper_test_pairs) if preset.paper_counts else (preset.train_pairs, preset.test_pairs)
    splits = {"train": train}
    if client_info(client_id).has_gt:
        splits["test"] = test
    return splits


@dataclass
class LabelledBox:
    box1: Box
    box2: Box
    cls: int

    def motion(self) -> np.ndarray:
        """World-frame rigid motion taking the frame-1 box onto the frame-2 box."""
        return self.box2.pose() @ inverse(self.box1.pose())


@dataclass
class BoxLabels:
    flow: np.ndarray  # (n1, 3) float32 ground-truth flow of pc1
    tracked1: np.ndarray  # (n1,) pc1 point inside a tracked box
    tracked2: np.ndarray  # (n2,) pc2 point inside a tracked box
    labels1: np.ndarray  # (n1,) int8 class id of pc1 (0 = static background)
    owner1: np.ndarray  # (n1,) index of the box holding each pc1 point, -1 for none


def box_flow(pc1: np.ndarray, pc2: np.ndarray, world_from_1: np.ndarray, world_from_2: np.ndarray,
             boxes: list[LabelledBox], margin: float = BOX_MARGIN) -> BoxLabels:
    """Ground truth of one pair from tracked boxes.

    ``pc1``/``pc2`` are in their own sensor frames; ``world_from_*`` place those frames in the
    world. A pc1 point in box b (enlarged by ``margin``) moves by b's rigid motion, any other
    point stays put in the world; the flow is the point's new position in frame 2's coordinates
    minus its old one (so the ego motion shows up for a moving sensor).
    """
    p1 = pc1.astype(np.float64)
    owner = points_in_boxes(apply(world_from_1, p1), [b.box1 for b in boxes], margin)
    labels = np.zeros(len(pc1), np.int8)
    flow = np.zeros_like(p1)  # a static sensor's static points: exactly zero
    to_frame2 = inverse(world_from_2)
    if not np.array_equal(world_from_1, world_from_2):  # moving sensor: static points carry the ego motion
        flow = apply(to_frame2 @ world_from_1, p1) - p1
    for i in np.unique(owner[owner >= 0]):
        inside = owner == i
        if boxes[i].box1 != boxes[i].box2:  # a box that did not move keeps its points in place
            flow[inside] = apply(to_frame2 @ boxes[i].motion() @ world_from_1, p1[inside]) - p1[inside]
        labels[inside] = boxes[i].cls
    w_pc2 = apply(world_from_2, pc2.astype(np.float64))
    tracked2 = points_in_boxes(w_pc2, [b.box2 for b in boxes], margin) >= 0
    return BoxLabels(flow.astype(np.float32), owner >= 0, tracked2, labels, owner)


@dataclass
class _FixedView:
    """A fixed sensor's rays and what they see of the static world alone (computed once per process)."""

    rays: np.ndarray
    static: Any  # LiDAR: object distances (n,); camera: noise-free (values, depths)


_VIEWS: dict[tuple, _FixedView] = {}


def _fixed_view(key: tuple, make: Callable[[], _FixedView]) -> _FixedView:
    if key not in _VIEWS:
        if len(_VIEWS) >= 8:
            _VIEWS.clear()
        _VIEWS[key] = make()
    return _VIEWS[key]


@dataclass
class _Frame:
    points: np.ndarray  # stored frame, float32
    world_from_stored: np.ndarray
    raw_points: int  # returns after ground removal, before the max_points bound
    rays: np.ndarray  # (n,) int32 index of each point's ray in the sweep (the same rays every frame)
    image: np.ndarray | None = None
    depth: np.ndarray | None = None


class _Sequence:
    """One traffic draw at one client, rendered frame by frame."""

    def __init__(self, client_id: str, split: str, index: int, n_frames: int, seed: int, preset: SizePreset, threads: int,
                 rsu: str | None = None):
        self.client_id, self.seed, self.preset, self.threads = client_id, seed, preset, threads
        self.key = (seed, client_id, split, index)
        self.moving = client_info(client_id).vehicle
        self.rays: np.ndarray | None = None  # mask of the sweep's rays this sequence keeps (lidar.ray_subset)
        self.dropped: np.ndarray | None = None  # rays without a return, the same in every frame
        self.labelled = split != "train"  # self-supervised training splits carry no labels
        self.profile: SensorProfile = sensor_profile(client_id) if rsu is None else virtual_profile(client_id, rsu)
        if preset.azimuth_decimation > 1:
            lidar_spec = replace(self.profile.lidar, azimuth_step_deg=self.profile.lidar.azimuth_step_deg * preset.azimuth_decimation)
            self.profile = replace(self.profile, lidar=lidar_spec)
        self.world: World = build_world(world_key(client_id), seed)
        rng = rng_for("sequence", *self.key)
        spec = self.profile.lidar
        half_fov = np.pi if spec.hfov_deg >= 360 else np.deg2rad(spec.hfov_deg / 2 + 25)
        radius = min(spec.range_m, ACTOR_RADIUS) + 5.0
        if self.moving:
            xy, yaw, _ = ego_trajectory(rng, self.world, n_frames)
            self.poses = [lidar.world_from_stored(x, y, a) for (x, y), a in zip(xy, yaw)]
            region = Region(float(xy[0, 0]), float(xy[0, 1]), float(yaw[0]), radius, half_fov)
            reserved = [ego_footprint(xy, yaw)]
        else:
            site = self.world.sites[site_index(client_id)]
            self.poses = [lidar.world_from_stored(site.x, site.y, site.yaw)] * n_frames
            region = Region(site.x, site.y, site.yaw, radius, half_fov)
            reserved = []
        self.tracks: list[Track] = simulate_traffic(rng, self.world, client_id, region, n_frames, reserved)
        self.meshes = ActorMeshes.of(self.tracks)
        # RSU-SF has camera data on training splits only (train_cam); evaluation needs none
        with_camera = self.profile.camera is not None and split == "train"
        self.camera: PinholeCamera | None = camera_for(self.profile).scaled(preset.camera_scale) if with_camera else None

    def _static_scene(self) -> FrameScene:
        return build_frame_scene(self.world, [], ActorMeshes.of([]), 0, self.threads)

    def _lidar(self, scene: FrameScene, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Rays of frame ``k`` and their object distances; a fixed RSU re-casts only rays near actors."""
        spec = self.profile.lidar
        world_from_sensor = self.poses[k] @ lidar.stored_from_sensor(self.profile.mount)
        if self.moving:
            rays = lidar.sweep_rays(spec, world_from_sensor)
            return rays, lidar.object_distances(scene, rays, self.threads)

        def make() -> _FixedView:
            rays = lidar.sweep_rays(spec, world_from_sensor)
            return _FixedView(rays, lidar.object_distances(self._static_scene(), rays, self.threads))

        view = _fixed_view(("lidar", self.client_id, self.seed, spec, self.profile.mount), make)
        candidates = visibility.lidar_candidates(spec, world_from_sensor, self.tracks, k)
        return view.rays, lidar.object_distances(scene, view.rays, self.threads, view.static, candidates)

    def _image(self, scene: FrameScene, k: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        camera, pose = self.camera, self.poses[k]
        if self.moving:
            return render(scene, camera, camera.rays(pose).reshape(-1, 6), rng, self.threads)

        def make() -> _FixedView:
            rays = camera.rays(pose).reshape(-1, 6)
            return _FixedView(rays, shade(self._static_scene(), rays, camera.height, self.threads))

        view = _fixed_view(("camera", self.client_id, self.seed, camera.width, self.profile.mount), make)
        pixels = visibility.camera_candidates(camera, pose, self.tracks, k)
        return render(scene, camera, view.rays, rng, self.threads, base=view.static, pixels=pixels)

    def frame(self, k: int) -> _Frame:
        scene = build_frame_scene(self.world, self.tracks, self.meshes, k, self.threads)
        rng = rng_for("frame", *self.key, k)
        sweep, distances = self._lidar(scene, k)
        if self.dropped is None:
            self.dropped = lidar.dropped_rays(self.profile.lidar, len(sweep), rng_for("dropout", *self.key))
        pts, ray = lidar.scan(scene, sweep, self.profile.lidar, rng, self.threads, distances, with_rays=True,
                              dropped=self.dropped)
        above = lidar.remove_ground(pts)  # world z == stored-frame z (ground plane z = 0)
        pts, ray = pts[above], ray[above]
        raw = len(pts)
        if self.rays is None:  # fixed by the first frame, for the whole sequence
            self.rays = lidar.ray_subset(len(sweep), raw, self.preset.max_points, rng_for("rays", *self.key))
        kept = self.rays[ray]
        pts, ray = pts[kept], ray[kept]
        kept = lidar.bound(len(pts), self.preset.max_points, rng)
        pts, ray = pts[kept], ray[kept]
        frame = _Frame(apply(inverse(self.poses[k]), pts.astype(np.float64)).astype(np.float32), self.poses[k], raw,
                       rays=ray.astype(np.int32))
        if self.camera is not None:
            frame.image, frame.depth = self._image(scene, k, rng)
        return frame

    def boxes(self, k1: int, k2: int) -> list[LabelledBox]:
        moving = [LabelledBox(t.box(k1), t.box(k2), t.cls) for t in self.tracks]
        parked = [LabelledBox(b, b, CAR) for b in self.world.parked]
        return moving + parked

    def pair(self, f1: _Frame, f2: _Frame, k: int, pair_id: str) -> ScenePair:
        if len(f1.points) == 0 or len(f2.points) == 0:
            raise RuntimeError(f"synthetic client '{self.client_id}' produced an empty frame (sequence {self.key}, frame {k})")
        pair = ScenePair(pair_id=pair_id, pc1=f1.points, pc2=f2.points, ray1=f1.rays, ray2=f2.rays,
                         meta={"client": self.client_id, "sequence": self.key[3], "frame": k, "raw_points": f1.raw_points})
        if self.labelled:
            boxes = self.boxes(k, k + 1)
            gt = box_flow(f1.points, f2.points, f1.world_from_stored, f2.world_from_stored, boxes)
            pair.flow, pair.tracked1, pair.tracked2, pair.labels1 = gt.flow, gt.tracked1, gt.tracked2, gt.labels1
            visible = np.unique(gt.owner1[gt.owner1 >= 0])
            pair.meta["objects"] = [int(sum(boxes[i].cls == c for i in visible)) for c in range(1, len(CLASS_NAMES))]
        if self.camera is not None:
            flow_px = dis_flow(f1.image, f2.image)
            pair.static_prob, pair.static_valid = point_static_probability(
                self.camera, f1.points, flow_px, f1.depth, self.profile.camera.width, DEFAULT_ALPHA)
        return pair


def synthesize_pairs(client_id: str, split: str, n_pairs: int, *, seed: int = 0, size: str = "smoke",
                     threads: int = 1, rsu: str | None = None) -> list[ScenePair]:
    """Deterministic pairs ``{split}-000000 ...`` of one client and split.

    Training pairs carry no labels; evaluation pairs carry flow, tracked masks and classes;
    image clients' training pairs carry ``static_prob``/``static_valid`` (RSU-SF's camera data
    exists for training only, as ``train_cam``). ``threads`` is the
    ray-casting thread count (1 inside parallel workers; results do not depend on it). ``rsu``
    installs ``client_id``'s sensors at another (virtual) RSU: its own mounting jitter
    (:func:`~fedrsu.data.sim.profiles.virtual_profile`).
    """
    preset = size_preset(size)
    client_info(client_id)
    out: list[ScenePair] = []
    for start in range(0, n_pairs, PAIRS_PER_SEQUENCE):
        count = min(PAIRS_PER_SEQUENCE, n_pairs - start)
        seq = _Sequence(client_id, split, start // PAIRS_PER_SEQUENCE, count + 1, seed, preset, threads, rsu)
        prev = seq.frame(0)
        for k in range(count):
            nxt = seq.frame(k + 1)
            out.append(seq.pair(prev, nxt, k, f"{split}-{start + k:06d}"))
            prev = nxt
    return out
