"""Pinhole projection, rendering and the optical-flow static probability of the image clients."""
import numpy as np
import pytest

from fedrsu.data.optical_flow import dis_flow, static_probability
from fedrsu.data.sim import lidar
from fedrsu.data.sim.camera import camera_for, point_static_probability, render
from fedrsu.data.sim.geometry import apply, box_mesh, inverse, rot_y, se3
from fedrsu.data.sim.profiles import sensor_profile
from fedrsu.data.sim.scene import ActorMeshes, build_frame_scene
from fedrsu.data.sim.synthetic import BOX_MARGIN
from fedrsu.data.sim.traffic import Track
from fedrsu.data.sim.world import BUILDING, CAR, World

CLIENT = "dair_v2x/yizhuang02"


def _camera_pose_in_stored_frame():
    """Camera centre and its right/down/forward axes, from Table 1's mount, independently of camera.py."""
    profile = sensor_profile(CLIENT)
    pitch = np.radians(profile.mount.pitch_deg)
    tilt = rot_y(pitch)
    offset = np.asarray(profile.camera.offset_m)
    centre = np.array([0.0, 0.0, profile.mount.height_m]) + tilt @ offset
    forward, left, up = tilt @ [1.0, 0, 0], tilt @ [0, 1.0, 0], tilt @ [0, 0, 1.0]
    return centre, -left, -up, forward


@pytest.mark.parametrize("right_deg, down_deg", [(0.0, 0.0), (-10.0, 0.0), (25.0, 12.0), (-40.0, -20.0)])
def test_projection_of_known_point_lands_on_expected_pixel(right_deg, down_deg):
    cam = camera_for(sensor_profile(CLIENT))
    f = 960.0 / np.tan(np.radians(50.0))  # 1920 px over Table 1's 100 deg
    centre, right, down, forward = _camera_pose_in_stored_frame()
    depth = 23.0
    point = centre + depth * (forward + np.tan(np.radians(right_deg)) * right + np.tan(np.radians(down_deg)) * down)
    uv, z = cam.project(point[None])
    expected = (959.5 + f * np.tan(np.radians(right_deg)), 639.5 + f * np.tan(np.radians(down_deg)))
    np.testing.assert_allclose(uv[0], expected, atol=1e-6)
    assert z[0] == pytest.approx(depth)
    pix, _, inside = cam.pixels(point[None])
    assert inside[0] and tuple(pix[0]) == (int(np.rint(expected[0])), int(np.rint(expected[1])))


def test_points_behind_or_outside_are_not_in_view():
    cam = camera_for(sensor_profile(CLIENT))
    centre, right, _, forward = _camera_pose_in_stored_frame()
    behind = centre - 10 * forward
    far_right = centre + 10 * forward + 20 * right  # 63 deg off axis, beyond the 50 deg half FOV
    _, _, inside = cam.pixels(np.stack([behind, far_right]))
    assert not inside.any()


def _scene_world() -> World:
    wall = box_mesh((1.0, 60.0, 8.0))
    v = apply(se3(np.eye(3), np.array([40.0, 0.0, 0.0])), wall[0].astype(np.float64)).astype(np.float32)
    return World("crossroads", (v, wall[1]), np.full(len(wall[1]), BUILDING, np.int8), [], [], [], np.zeros((0, 3)))


def _car(step: float) -> Track:
    centres = np.array([[16.0, -1.0, 0.8], [16.0, -1.0 + step, 0.8]])
    return Track(0, CAR, (4.5, 1.9, 1.6), centres, np.array([np.pi / 2, np.pi / 2]), 0.7)


def test_rendered_rays_and_projection_agree():
    profile = sensor_profile(CLIENT)
    cam = camera_for(profile).scaled(0.25)
    pose = lidar.world_from_stored(3.0, -2.0, 0.4)
    world, car = _scene_world(), _car(0.0)
    scene = build_frame_scene(world, [car], ActorMeshes.of([car]), 0)
    rays = cam.rays(pose).reshape(-1, 6)
    _, depth = render(scene, cam, rays, np.random.default_rng(0))
    rows, cols = np.nonzero(np.isfinite(depth))
    pick = np.random.default_rng(1).choice(len(rows), 500, replace=False)
    r, c = rows[pick], cols[pick]
    ray = rays.reshape(cam.height, cam.width, 6)[r, c]
    hit_world = ray[:, :3] + depth[r, c, None] * ray[:, 3:]
    pix, z, inside = cam.pixels(apply(inverse(pose), hit_world.astype(np.float64)))
    assert inside.all() and np.array_equal(pix[:, 0], c) and np.array_equal(pix[:, 1], r)
    np.testing.assert_allclose(z, depth[r, c], rtol=1e-4)


def test_optical_flow_static_probability_high_on_background_low_on_moving_object():
    profile = sensor_profile(CLIENT)
    cam = camera_for(profile).scaled(0.5)
    pose = lidar.world_from_stored(0.0, 0.0, 0.0)
    world, car = _scene_world(), _car(0.35)
    meshes = ActorMeshes.of([car])
    scenes = [build_frame_scene(world, [car], meshes, k) for k in (0, 1)]
    rays = cam.rays(pose).reshape(-1, 6)
    (img1, depth1), (img2, _) = (render(s, cam, rays, np.random.default_rng(k)) for k, s in enumerate(scenes))
    assert img1.std() > 10, "the rendered frame carries texture"
    flow = dis_flow(img1, img2)
    sweep = lidar.sweep_rays(profile.lidar, pose @ lidar.stored_from_sensor(profile.mount))
    pts = lidar.scan(scenes[0], sweep, profile.lidar, np.random.default_rng(2))
    pts = pts[lidar.remove_ground(pts)].astype(np.float32)
    on_car = car.box(0).contains(pts.astype(np.float64), BOX_MARGIN)
    s, valid = point_static_probability(cam, pts, flow, depth1, profile.camera.width)
    assert (valid & on_car).sum() > 50 and (valid & ~on_car).sum() > 50
    assert np.median(s[valid & ~on_car]) > 0.85
    assert np.median(s[valid & on_car]) < 0.05
    assert np.all(s[~valid] == 1.0)


def test_static_probability_formula():
    f = np.array([[0.0, 0.0], [3.0, 4.0]])
    np.testing.assert_allclose(static_probability(f, alpha=2.0), [1.0, np.exp(-10.0)], rtol=1e-6)


def test_dis_rejects_mismatched_images():
    with pytest.raises(ValueError, match="uint8"):
        dis_flow(np.zeros((8, 8), np.uint8), np.zeros((8, 9), np.uint8))
    with pytest.raises(ValueError, match="DIS preset"):
        dis_flow(np.zeros((8, 8), np.uint8), np.zeros((8, 8), np.uint8), preset="slow")
