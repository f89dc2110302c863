"""Sensor profiles of the 21 RSU-SF clients, from the paper's Table 1 ("RSU-SF setup").

Per client: the LiDAR device, channels, horizontal/vertical FOV, range, range accuracy and
rate; the installation height and downward angle; the camera rate and resolution where the
client has images (DAIR-V2X clients 0-6 and Campus 14-16); and the paper's per-client sample
counts (Sec. IV-A). Where Table 1 gives one value for a group, each client of the group gets a
small deterministic jitter of its mounting so that no two RSUs are identical.

Values Table 1 does not give (azimuth resolution, how the beams are spread over the vertical
FOV, where the FOV sits relative to the boresight, the camera's focal length) are taken from the
devices' public data sheets and marked as such. The Campus text (Sec. IV-A) says 45 deg and 10 m,
Table 1 says 30 deg and ~6 m; the table is used here.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import numpy as np

from fedrsu.catalog import CLIENTS, client_info
from fedrsu.common.seeding import rng_for


@dataclass(frozen=True)
class LidarSpec:
    device: str
    channels: int
    hfov_deg: float
    vfov_deg: tuple[float, float]  # (lowest, highest) beam elevation relative to the boresight
    range_m: float
    range_accuracy_m: float  # 1-sigma range noise along each ray
    rate_hz: float = 10.0
    azimuth_step_deg: float = 0.2  # data sheet value at 10 Hz
    beam_layout: str = "uniform"  # uniform | centre_dense (finer spacing near the horizon)
    dropout: float = 0.03  # share of rays without a return (dark or specular surfaces)

    @property
    def vfov_span(self) -> float:
        return self.vfov_deg[1] - self.vfov_deg[0]

    def elevations_deg(self) -> np.ndarray:
        """The ``channels`` beam elevations (ascending), relative to the sensor boresight."""
        lo, hi = self.vfov_deg
        q = np.linspace(0.0, 1.0, self.channels)
        if self.beam_layout == "uniform":
            return lo + q * (hi - lo)
        if self.beam_layout == "centre_dense":
            # density 3x higher in the band [-3, +3] deg around 0 (or the FOV centre when 0 is outside)
            centre = 0.0 if lo < 0.0 < hi else (lo + hi) / 2
            grid = np.linspace(lo, hi, 2049)
            density = np.where(np.abs(grid - centre) <= 3.0, 3.0, 1.0)
            cdf = np.concatenate([[0.0], np.cumsum((density[1:] + density[:-1]) / 2 * np.diff(grid))])
            return np.interp(q, cdf / cdf[-1], grid)
        raise ValueError(f"unknown beam_layout '{self.beam_layout}' of LiDAR '{self.device}'")

    def azimuths_deg(self) -> np.ndarray:
        """Firing azimuths relative to the boresight (+ = to the left)."""
        n = int(round(self.hfov_deg / self.azimuth_step_deg))
        if self.hfov_deg >= 360.0:
            return -180.0 + np.arange(n) * (360.0 / n)
        return np.linspace(-self.hfov_deg / 2, self.hfov_deg / 2, n + 1)


@dataclass(frozen=True)
class CameraSpec:
    width: int
    height: int
    rate_hz: float
    hfov_deg: float  # the LiDAR is cropped to the camera view on DAIR-V2X, so both share 100 deg
    offset_m: tuple[float, float, float] = (0.05, 0.0, -0.15)  # camera origin in the LiDAR frame


@dataclass(frozen=True)
class Mount:
    height_m: float
    pitch_deg: float  # installation angle: downward tilt of the boresight
    x: float = 0.0  # world position of the pole and heading of the boresight (set by the scene)
    y: float = 0.0
    yaw_deg: float = 0.0


@dataclass(frozen=True)
class SensorProfile:
    client_id: str
    table_index: int
    lidar: LidarSpec
    mount: Mount
    camera: CameraSpec | None
    paper_train_pairs: int
    paper_test_pairs: int

    def with_mount(self, **changes: float) -> "SensorProfile":
        return replace(self, mount=replace(self.mount, **changes))


# Devices of Table 1 (channels, FOVs, range, accuracy from the table; steps/layouts from data sheets)
# The Jaguar's 40 deg sit at -15..+25 deg about its boresight: tilted down 30 deg it then sees to ~70 m,
# as the released RSU-SF sample does (99th percentile horizontal range 54 m); centred, it would stop at 34 m.
JAGUAR = LidarSpec("Innovusion Jaguar", 300, 100.0, (-15.0, 25.0), 280.0, 0.03, azimuth_step_deg=0.1, beam_layout="centre_dense")
HDL64 = LidarSpec("Velodyne HDL-64E", 64, 360.0, (-24.5, 2.0), 120.0, 0.02, azimuth_step_deg=0.17)
PANDAR64 = LidarSpec("Hesai Pandar64", 64, 360.0, (-25.0, 15.0), 200.0, 0.025, beam_layout="centre_dense")
PANDARQT = LidarSpec("Hesai PandarQT", 64, 360.0, (-52.1, 52.1), 20.0, 0.03, azimuth_step_deg=0.6)
VLP16 = LidarSpec("Velodyne VLP-16", 16, 360.0, (-15.0, 15.0), 100.0, 0.03)
RUBY_LITE = LidarSpec("RoboSense Ruby-Lite", 80, 360.0, (-25.0, 15.0), 230.0, 0.03, beam_layout="centre_dense")
LEISHEN_C32 = LidarSpec("Leishen C32", 32, 100.0, (-16.0, 15.0), 100.0, 0.03, azimuth_step_deg=0.18)
VLS128 = LidarSpec("Velodyne VLS-128", 128, 100.0, (-25.0, 15.0), 245.0, 0.03, beam_layout="centre_dense")

DAIR_CAMERA = CameraSpec(1920, 1280, 25.0, 100.0)
CAMPUS_CAMERA = CameraSpec(1920, 1280, 20.0, 100.0)

# Sample counts per client (Sec. IV-A): DAIR-V2X 6,834 train / 3,152 val pairs over 7 RSUs; LUMPI 2,400
# training frames per RSU; IPS300+ ~3,000 frames with 600 labelled over 2 RSUs; Campus ~6,000 frames with
# 1,200 annotated over 3 RSUs. Vehicle clients: not stated, taken equal to their DAIR-V2X RSU counterpart.
_PAPER_COUNTS = {"dair_v2x": (976, 450), "lumpi": (2400, 0), "ips300": (1200, 300), "campus": (1600, 400), "vehicle": (976, 0)}


def _lidar_and_mount(dataset: str, name: str) -> tuple[LidarSpec, Mount, CameraSpec | None]:
    if dataset == "dair_v2x":
        return JAGUAR, Mount(6.0, 30.0), DAIR_CAMERA
    if dataset == "lumpi":
        device = {"client0": HDL64, "client1": PANDAR64, "client2": PANDARQT}.get(name, VLP16)
        return device, Mount(5.0, 0.0), None
    if dataset == "ips300":
        return RUBY_LITE, Mount(5.5, 0.0), None
    if dataset == "campus":
        return LEISHEN_C32, Mount(6.0, 30.0), CAMPUS_CAMERA
    if dataset == "vehicle":
        return VLS128, Mount(2.0, 0.0), None
    raise ValueError(f"no sensor profile for dataset '{dataset}'")


def _jitter(mount: Mount, client_id: str, vehicle: bool) -> Mount:
    """Per-RSU variation of height (+-0.5 m) and angle (+-2 deg) around Table 1's '~' values."""
    if vehicle:
        return mount
    rng = rng_for("mount", client_id)
    pitch = mount.pitch_deg + (rng.uniform(-2.0, 2.0) if mount.pitch_deg else 0.0)
    return replace(mount, height_m=mount.height_m + rng.uniform(-0.5, 0.5), pitch_deg=pitch)


@functools.cache
def _profiles() -> dict[str, SensorProfile]:
    """Every catalogue client's profile, built once."""
    out = {}
    for info in CLIENTS:
        lidar, mount, camera = _lidar_and_mount(info.dataset, info.name)
        assert (camera is not None) == info.camera, info.client_id
        train, test = _PAPER_COUNTS[info.dataset]
        out[info.client_id] = SensorProfile(info.client_id, info.index, lidar, _jitter(mount, info.client_id, info.vehicle),
                                            camera, train, test if info.has_gt else 0)
    return out


def virtual_profile(client_id: str, rsu: str) -> SensorProfile:
    """``client_id``'s profile as installed at another RSU ``rsu`` (a population's virtual RSU):
    the same devices, the mounting jittered for ``rsu`` as each catalogue RSU's is for itself."""
    info = client_info(client_id)
    _, mount, _ = _lidar_and_mount(info.dataset, info.name)
    return replace(sensor_profile(client_id), mount=_jitter(mount, rsu, info.vehicle))


def sensor_profile(client_id: str) -> SensorProfile:
    """The Table 1 profile of ``client_id`` (mount position/yaw are placed later by the scene)."""
    client_info(client_id)  # clear error for unknown ids
    return _profiles()[client_id]
