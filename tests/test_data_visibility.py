"""Re-casting only the rays that can reach an actor gives exactly the full cast, with fewer rays."""
import numpy as np
import pytest

from fedrsu.data.sim import lidar, visibility
from fedrsu.data.sim.camera import render, shade
from fedrsu.data.sim.scene import ActorMeshes, build_frame_scene
from fedrsu.data.sim.synthetic import SIZES, _Sequence


@pytest.mark.parametrize("client_id", ["dair_v2x/yizhuang08", "lumpi/client1", "campus/rsu2"])
def test_incremental_cast_equals_full_cast(client_id):
    seq = _Sequence(client_id, "train", 0, 3, 0, SIZES["small"], 1)
    static = build_frame_scene(seq.world, [], ActorMeshes.of([]), 0)
    pose = seq.poses[0]
    world_from_sensor = pose @ lidar.stored_from_sensor(seq.profile.mount)
    rays = lidar.sweep_rays(seq.profile.lidar, world_from_sensor)
    base = lidar.object_distances(static, rays)
    for k in (0, 2):
        scene = build_frame_scene(seq.world, seq.tracks, seq.meshes, k)
        cand = visibility.lidar_candidates(seq.profile.lidar, world_from_sensor, seq.tracks, k)
        assert 0 < len(cand) < 0.9 * len(rays)
        full = lidar.object_distances(scene, rays)
        assert np.array_equal(lidar.object_distances(scene, rays, base=base, candidates=cand), full)
        assert np.isfinite(full).sum() > 100
    if seq.camera is None:
        return
    img_rays = seq.camera.rays(pose).reshape(-1, 6)
    img_base = shade(static, img_rays, seq.camera.height)
    scene = build_frame_scene(seq.world, seq.tracks, seq.meshes, 1)
    pixels = visibility.camera_candidates(seq.camera, pose, seq.tracks, 1)
    assert 0 < len(pixels) < len(img_rays)
    full_img, full_depth = render(scene, seq.camera, img_rays, np.random.default_rng(4))
    inc_img, inc_depth = render(scene, seq.camera, img_rays, np.random.default_rng(4), base=img_base, pixels=pixels)
    assert np.array_equal(full_img, inc_img) and np.array_equal(full_depth, inc_depth)


def test_actor_next_to_the_sensor_selects_every_ray():
    seq = _Sequence("lumpi/client3", "train", 0, 2, 0, SIZES["smoke"], 1)
    track = seq.tracks[0]
    site = seq.poses[0] @ lidar.stored_from_sensor(seq.profile.mount)
    track.centres[0] = site[:3, 3] - np.array([0.0, 0.0, 4.0])  # right under the pole
    cand = visibility.lidar_candidates(seq.profile.lidar, site, [track], 0)
    assert len(cand) == seq.profile.lidar.channels * len(seq.profile.lidar.azimuths_deg())
