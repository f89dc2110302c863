"""Every client's simulated LiDAR respects its Table 1 profile: FOV, range, beam count."""
import numpy as np
import pytest

from fedrsu.catalog import ALL_CLIENT_IDS, CLIENTS, client_info
from fedrsu.data.sim.geometry import apply, inverse
from fedrsu.data.sim.lidar import GROUND_THRESHOLD, stored_from_sensor
from fedrsu.data.sim.profiles import sensor_profile
from fedrsu.data.sim.synthetic import synthesize_pairs

TABLE1 = {  # (device keyword, channels, horizontal FOV, vertical FOV, range m, accuracy cm, height ~m, angle deg)
    "dair_v2x": ("Jaguar", 300, 100, 40, 280, 3, 6.0, 30),
    "lumpi/client0": ("HDL-64", 64, 360, 26.5, 120, 2, 5.0, 0),
    "lumpi/client1": ("Pandar64", 64, 360, 40, 200, 2.5, 5.0, 0),
    "lumpi/client2": ("PandarQT", 64, 360, 104.2, 20, 3, 5.0, 0),
    "lumpi/client3": ("VLP-16", 16, 360, 30, 100, 3, 5.0, 0),
    "lumpi/client4": ("VLP-16", 16, 360, 30, 100, 3, 5.0, 0),
    "ips300": ("Ruby-Lite", 80, 360, 40, 230, 3, 5.5, 0),
    "campus": ("C32", 32, 100, 31, 100, 3, 6.0, 30),
    "vehicle": ("128", 128, 100, 40, 245, 3, 2.0, 0),
}


def _table_row(client_id: str):
    return TABLE1.get(client_id) or TABLE1[client_id.split("/")[0]]


@pytest.mark.parametrize("client_id", ALL_CLIENT_IDS)
def test_profile_matches_table1(client_id):
    device, channels, hfov, vfov, rng_m, acc_cm, height, angle = _table_row(client_id)
    p = sensor_profile(client_id)
    assert device in p.lidar.device
    assert (p.lidar.channels, p.lidar.hfov_deg, p.lidar.range_m) == (channels, hfov, rng_m)
    assert p.lidar.vfov_span == pytest.approx(vfov, abs=0.05)
    assert p.lidar.range_accuracy_m == pytest.approx(acc_cm / 100)
    assert p.lidar.rate_hz == 10
    assert abs(p.mount.height_m - height) <= 0.5 and abs(p.mount.pitch_deg - angle) <= 2.0
    assert len(p.lidar.elevations_deg()) == channels
    assert (p.camera is not None) == client_info(client_id).camera
    if p.camera is not None:
        assert (p.camera.width, p.camera.height) == (1920, 1280)
        assert p.camera.rate_hz == (25 if client_id.startswith("dair") else 20)


def test_mounts_differ_between_rsus_of_one_dataset():
    mounts = {(sensor_profile(c).mount.height_m, sensor_profile(c).mount.pitch_deg) for c in ALL_CLIENT_IDS if c.startswith("dair_v2x/")}
    assert len(mounts) == 7


def _sensor_angles(client_id: str, pc: np.ndarray):
    mount = sensor_profile(client_id).mount
    p = apply(inverse(stored_from_sensor(mount)), pc.astype(np.float64))
    r = np.linalg.norm(p, axis=1)
    return np.degrees(np.arcsin(p[:, 2] / r)), np.degrees(np.arctan2(p[:, 1], p[:, 0])), r


@pytest.mark.parametrize("client_id", [c.client_id for c in CLIENTS])
def test_simulated_cloud_respects_fov_range_and_beams(client_id):
    spec = sensor_profile(client_id).lidar
    pair = synthesize_pairs(client_id, "train", 1, seed=0, size="smoke")[0]
    for pc in (pair.pc1, pair.pc2):
        assert len(pc) > 50
        el, az, r = _sensor_angles(client_id, pc)
        beams = spec.elevations_deg()
        nearest = np.abs(el[:, None] - beams[None, :]).min(axis=1)
        assert nearest.max() < 2e-3, "every return lies on one of the profile's beams"
        assert len(np.unique(np.abs(el[:, None] - beams[None, :]).argmin(axis=1))) <= spec.channels
        assert el.min() >= spec.vfov_deg[0] - 1e-3 and el.max() <= spec.vfov_deg[1] + 1e-3
        if spec.hfov_deg < 360:
            assert np.abs(az).max() <= spec.hfov_deg / 2 + 1e-3
        assert r.max() <= spec.range_m + 6 * spec.range_accuracy_m
        assert pc[:, 2].min() > GROUND_THRESHOLD, "ground removed by the height threshold"


def test_short_range_sensor_sees_less_than_long_range_ones():
    qt = synthesize_pairs("lumpi/client2", "train", 1, size="small")[0]  # PandarQT, 20 m
    hdl = synthesize_pairs("lumpi/client0", "train", 1, size="small")[0]  # HDL-64, 120 m
    assert np.linalg.norm(qt.pc1[:, :2], axis=1).max() < 21
    assert np.linalg.norm(hdl.pc1[:, :2], axis=1).max() > 40
