"""Box-derived ground truth on hand-built scenes: exact rigid motion inside, zero (or ego motion) outside."""
import numpy as np
import pytest

from fedrsu.data.sim import lidar
from fedrsu.data.sim.geometry import Box, apply, box_mesh, inverse, points_in_boxes, rot_z, se3
from fedrsu.data.sim.profiles import HDL64, Mount
from fedrsu.data.sim.scene import ActorMeshes, build_frame_scene
from fedrsu.data.sim.synthetic import BOX_MARGIN, LabelledBox, box_flow
from fedrsu.data.sim.traffic import Track
from fedrsu.data.sim.world import BUILDING, CAR, World


def _world() -> World:
    wall = box_mesh((2.0, 30.0, 6.0))
    v = apply(se3(np.eye(3), np.array([-20.0, 0.0, 0.0])), wall[0].astype(np.float64)).astype(np.float32)
    return World("crossroads", (v, wall[1]), np.full(len(wall[1]), BUILDING, np.int8), [], [], [], np.zeros((0, 3)))


def _track(shift=(0.6, 0.2), dyaw=0.05) -> Track:
    size = (4.5, 1.9, 1.6)
    centres = np.array([[12.0, 3.0, 0.8], [12.0 + shift[0], 3.0 + shift[1], 0.8]])
    return Track(0, CAR, size, centres, np.array([0.3, 0.3 + dyaw]), 0.5)


def _scan(world, tracks, k, world_from_stored, seed=0):
    scene = build_frame_scene(world, tracks, ActorMeshes.of(tracks), k)
    mount = Mount(5.0, 0.0)
    rays = lidar.sweep_rays(HDL64, world_from_stored @ lidar.stored_from_sensor(mount))
    pts = lidar.scan(scene, rays, HDL64, np.random.default_rng(seed))
    pts = pts[lidar.remove_ground(pts)]
    return apply(inverse(world_from_stored), pts.astype(np.float64)).astype(np.float32)


def test_moving_box_points_get_exactly_its_rigid_motion_and_static_points_zero():
    world, track = _world(), _track()
    pose = lidar.world_from_stored(0.0, 0.0, 0.0)
    pc1, pc2 = _scan(world, [track], 0, pose), _scan(world, [track], 1, pose, seed=1)
    boxes = [LabelledBox(track.box(0), track.box(1), CAR)]
    gt = box_flow(pc1, pc2, pose, pose, boxes)
    inside = track.box(0).contains(pc1.astype(np.float64), BOX_MARGIN)
    assert inside.sum() > 100 and (~inside).sum() > 100, "the scan sees both the car and the wall"
    motion = track.pose(1) @ inverse(track.pose(0))
    expected = apply(motion, pc1[inside].astype(np.float64)) - pc1[inside]
    np.testing.assert_allclose(gt.flow[inside], expected, atol=1e-5)
    rel_yaw = np.arctan2(motion[1, 0], motion[0, 0])
    assert rel_yaw == pytest.approx(0.05)
    assert np.all(gt.flow[~inside] == 0.0)
    assert np.array_equal(gt.tracked1, inside) and np.all(gt.labels1[inside] == CAR) and np.all(gt.labels1[~inside] == 0)
    assert np.array_equal(gt.tracked2, track.box(1).contains(pc2.astype(np.float64), BOX_MARGIN))
    # frame-1 car points moved by the GT flow lie on the frame-2 car surface the LiDAR saw
    moved = pc1[inside] + gt.flow[inside]
    d = np.linalg.norm(moved[:, None, :] - pc2[gt.tracked2][None, :, :], axis=2).min(axis=1)
    assert np.median(d) < 0.15


def test_parked_box_is_tracked_with_zero_flow():
    world, track = _world(), _track(shift=(0.0, 0.0), dyaw=0.0)
    pose = lidar.world_from_stored(0.0, 0.0, 0.0)
    pc1 = _scan(world, [track], 0, pose)
    gt = box_flow(pc1, pc1, pose, pose, [LabelledBox(track.box(0), track.box(1), CAR)])
    assert gt.tracked1.any() and np.all(gt.flow == 0.0)


def test_moving_sensor_static_points_get_the_ego_motion():
    world = _world()
    ego1 = lidar.world_from_stored(0.0, 0.0, 0.0)
    ego2 = lidar.world_from_stored(1.0, 0.1, 0.02)  # 10 m/s forward, slight turn
    pc1 = _scan(world, [], 0, ego1)
    gt = box_flow(pc1, pc1, ego1, ego2, [])
    expected = apply(inverse(ego2) @ ego1, pc1.astype(np.float64)) - pc1
    np.testing.assert_allclose(gt.flow, expected, atol=1e-5)
    assert np.abs(gt.flow[:, 0]).mean() > 0.9 and not gt.tracked1.any()


def test_margin_enlarges_boxes_by_twenty_percent():
    box = Box((0.0, 0.0, 1.0), (4.0, 2.0, 2.0), 0.0)
    pts = np.array([[2.3, 0.0, 1.0], [2.5, 0.0, 1.0], [0.0, 1.15, 1.0], [0.0, 1.25, 1.0]])
    assert list(box.contains(pts, 0.2)) == [True, False, True, False]
    rotated = Box((0.0, 0.0, 1.0), (4.0, 2.0, 2.0), np.pi / 2)
    assert list(rotated.contains(pts @ rot_z(np.pi / 2).T, 0.2)) == [True, False, True, False]


def test_points_in_boxes_matches_brute_force():
    rng = np.random.default_rng(3)
    pts = rng.uniform(-30, 30, (5000, 3)) * np.array([1, 1, 0.05]) + np.array([0, 0, 1.0])
    boxes = [Box((*rng.uniform(-25, 25, 2), 0.8), (4.5, 1.9, 1.6), rng.uniform(-3, 3)) for _ in range(40)]
    owner = points_in_boxes(pts, boxes, 0.2)
    brute = np.full(len(pts), -1)
    for i, b in reversed(list(enumerate(boxes))):
        brute[b.contains(pts, 0.2)] = i
    assert np.array_equal(owner, brute) and (owner >= 0).sum() > 20
