"""Calibrated pinhole cameras of the image clients and frame rendering by ray casting.

The camera shares the LiDAR's pole and tilt (DAIR-V2X crops the LiDAR to the camera view, so
both cover Table 1's 100 deg) with a small lever-arm offset. ``cam_from_stored`` plays the role
of RSU-SF's ``lidar_to_next_cam`` [R|t] and ``intrinsics`` of ``next_cam_intrinstic`` (K). Pixel
centres sit at integer coordinates (OpenCV convention), so a point projects to pixel
``round(u), round(v)``.

Frames are rendered by casting one ray per pixel into the same mesh the LiDAR sees. Every
surface carries a tileable multi-octave noise texture in its own object frame, so texture moves
rigidly with its actor and stays fixed on static structure, which is what optical flow needs.
``point_static_probability`` reads the optical flow of two rendered frames at each LiDAR point
and turns it into the paper's static probability (Sec. III-B, :mod:`fedrsu.data.optical_flow`).
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np

from fedrsu.data.optical_flow import DEFAULT_ALPHA, static_probability
from fedrsu.data.sim.geometry import apply, inverse, rotate, se3
from fedrsu.data.sim.lidar import stored_from_sensor
from fedrsu.data.sim.profiles import SensorProfile
from fedrsu.data.sim.scene import FrameScene
from fedrsu.data.sim.world import BUILDING, GROUND, POLE, VEGETATION, VEHICLE

# OpenCV camera axes (x right, y down, z forward) expressed in the sensor frame (x forward, y left, z up)
CAM_FROM_SENSOR_ROT = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])

_MATERIALS = {GROUND: (0.35, 0.12), BUILDING: (0.62, 0.15), POLE: (0.5, 0.05), VEGETATION: (0.3, 0.08), VEHICLE: (0.55, 0.05)}
_ALBEDO = np.array([_MATERIALS[m][0] for m in sorted(_MATERIALS)], np.float32)  # grey level per material id
_TEXEL_M = np.array([_MATERIALS[m][1] for m in sorted(_MATERIALS)], np.float32)  # texture cell size in metres
_LIGHT = np.array([0.35, 0.25, 0.9]) / np.linalg.norm([0.35, 0.25, 0.9])
TEXTURE_SIZE = 256


@dataclass(frozen=True)
class PinholeCamera:
    intrinsics: np.ndarray  # (3, 3) K
    width: int
    height: int
    cam_from_stored: np.ndarray  # (4, 4) the LiDAR (stored frame) to camera transform

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (n, 2) as (u, v) and depth (n,) of stored-frame points."""
        pc = apply(self.cam_from_stored, points.astype(np.float64))
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = rotate(pc, self.intrinsics)[:, :2] / z[:, None]
        return uv, z

    def pixels(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Integer pixel (col, row), depth, and whether the point is in front and inside the image."""
        uv, z = self.project(points)
        inside = (z > 0.1) & np.all(np.isfinite(uv), axis=1)
        col = np.where(inside, np.rint(uv[:, 0]), -1).astype(np.int64)
        row = np.where(inside, np.rint(uv[:, 1]), -1).astype(np.int64)
        inside &= (col >= 0) & (col < self.width) & (row >= 0) & (row < self.height)
        return np.stack([col, row], 1), z, inside

    def scaled(self, factor: float) -> "PinholeCamera":
        """The same camera rendered at ``factor`` times the resolution (optical flow budget)."""
        if factor == 1.0:
            return self
        w, h = max(8, int(round(self.width * factor))), max(8, int(round(self.height * factor)))
        k = self.intrinsics.copy()
        k[0, 0] *= w / self.width
        k[1, 1] *= h / self.height
        k[0, 2], k[1, 2] = (w - 1) / 2, (h - 1) / 2
        return replace(self, intrinsics=k, width=w, height=h)

    def rays(self, world_from_stored: np.ndarray) -> np.ndarray:
        """(H, W, 6) world rays through every pixel centre; the hit distance is the depth."""
        k = self.intrinsics
        u, v = np.meshgrid(np.arange(self.width), np.arange(self.height))
        d_cam = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u, dtype=float)], -1)
        world_from_cam = world_from_stored @ inverse(self.cam_from_stored)
        rays = np.empty((self.height, self.width, 6), np.float32)
        rays[..., :3] = world_from_cam[:3, 3]
        rays[..., 3:] = rotate(d_cam.reshape(-1, 3), world_from_cam[:3, :3]).reshape(d_cam.shape)
        return rays


def camera_for(profile: SensorProfile) -> PinholeCamera:
    """The calibrated camera of an image client (Table 1 resolution, the LiDAR's mount)."""
    spec = profile.camera
    if spec is None:
        raise ValueError(f"client '{profile.client_id}' has no camera (Table 1 modality: PC only)")
    f = (spec.width / 2) / np.tan(np.deg2rad(spec.hfov_deg) / 2)
    k = np.array([[f, 0.0, (spec.width - 1) / 2], [0.0, f, (spec.height - 1) / 2], [0.0, 0.0, 1.0]])
    offset = np.asarray(spec.offset_m)
    cam_from_sensor = se3(CAM_FROM_SENSOR_ROT, -CAM_FROM_SENSOR_ROT @ offset)
    cam_from_stored = cam_from_sensor @ inverse(stored_from_sensor(profile.mount))
    return PinholeCamera(k, spec.width, spec.height, cam_from_stored)


@lru_cache(maxsize=1)
def texture() -> np.ndarray:
    """A tileable (periodic) multi-octave noise texture around 0.5, identical in every process."""
    rng = np.random.default_rng(20240409)
    noise = np.fft.fft2(rng.normal(size=(TEXTURE_SIZE, TEXTURE_SIZE)))
    f = np.fft.fftfreq(TEXTURE_SIZE)
    r2 = f[:, None] ** 2 + f[None, :] ** 2
    out = np.zeros((TEXTURE_SIZE, TEXTURE_SIZE))
    for sigma in (0.7, 1.5, 3.0, 8.0):  # equal-energy octaves: fine detail for the flow, blobs for shape
        layer = np.real(np.fft.ifft2(noise * np.exp(-2 * (np.pi * sigma) ** 2 * r2)))
        out += layer / layer.std()
    out = (out - out.mean()) / out.std()
    return np.clip(0.5 + 0.2 * out, 0.0, 1.0).astype(np.float32)


def _sample(tex: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Bilinear lookup of the periodic texture at texel coordinates (a, b)."""
    n = tex.shape[0]  # a power of two: wrap with a bit mask
    flat = tex.reshape(-1)
    a0, b0 = np.floor(a), np.floor(b)
    fa, fb = (a - a0).astype(np.float32), (b - b0).astype(np.float32)
    i0, j0 = a0.astype(np.int32) & (n - 1), b0.astype(np.int32) & (n - 1)
    i1, j1 = (i0 + 1) & (n - 1), (j0 + 1) & (n - 1)
    r0, r1 = i0 * n, i1 * n
    top = flat[r0 + j0] + (flat[r0 + j1] - flat[r0 + j0]) * fb
    bottom = flat[r1 + j0] + (flat[r1 + j1] - flat[r1 + j0]) * fb
    return top + (bottom - top) * fa


def shade(scene: FrameScene, rays: np.ndarray, height: int, threads: int = 1,
          pixels: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free grey values and depths of ``rays`` (all pixels, or the flat indices ``pixels``)."""
    rows = np.arange(len(rays)) // (len(rays) // height)
    if pixels is not None:
        rays, rows = rays[pixels], rows[pixels]
    hits = scene.cast(rays, threads, normals=True)
    value = np.empty(len(rays), np.float32)
    sky = hits.obj < 0
    value[sky] = 0.85 - 0.2 * rows[sky] / height  # sky gradient
    idx = np.nonzero(~sky)[0]
    obj, mat, normal = hits.obj[idx], hits.material[idx], hits.normal[idx]
    local = rays[idx, :3] + hits.t[idx, None] * rays[idx, 3:]  # world point; actors: into their box frame
    n_local = normal.copy()
    actor = np.nonzero(obj > 0)[0]
    if len(actor):  # yaw-only boxes: rotate (x, y) by -yaw about the box centre
        o = obj[actor]
        c, s = np.cos(scene.object_yaw[o]), np.sin(scene.object_yaw[o])
        d = local[actor] - scene.object_translation[o]
        local[actor] = np.stack([c * d[:, 0] + s * d[:, 1], c * d[:, 1] - s * d[:, 0], d[:, 2]], 1)
        nx, ny = normal[actor, 0], normal[actor, 1]
        n_local[actor, 0], n_local[actor, 1] = c * nx + s * ny, c * ny - s * nx
    axis = np.argmax(np.abs(n_local), axis=1)  # tri-planar mapping: drop the normal's dominant axis
    first = np.where(axis == 0, local[:, 1], local[:, 0])
    second = np.where(axis == 2, local[:, 1], local[:, 2])
    texel = _TEXEL_M[mat]
    tex = _sample(texture(), first / texel, second / texel)
    albedo = np.where(obj > 0, scene.object_albedo[obj], _ALBEDO[mat])
    lambert = 0.45 + 0.55 * np.abs(normal[:, 0] * _LIGHT[0] + normal[:, 1] * _LIGHT[1] + normal[:, 2] * _LIGHT[2])
    value[idx] = albedo * lambert * (0.5 + tex)
    return value, hits.t


def render(scene: FrameScene, camera: PinholeCamera, rays: np.ndarray, rng: np.random.Generator,
           threads: int = 1, noise: float = 1.0, base: tuple[np.ndarray, np.ndarray] | None = None,
           pixels: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A grey-level image (H, W) uint8 and its depth map (H, W) float32 (inf where sky).

    ``rays`` are ``camera.rays(world_from_stored).reshape(-1, 6)`` (reusable for a fixed camera).
    With ``base`` (:func:`shade` of the static world alone) only ``pixels`` (every pixel an actor
    can cover, :mod:`fedrsu.data.sim.visibility`) are cast and shaded again. Sensor noise of
    ``noise`` grey levels is added.
    """
    if base is None:
        value, depth = shade(scene, rays, camera.height, threads)
    else:
        value, depth = base[0].copy(), base[1].copy()
        if len(pixels):
            value[pixels], depth[pixels] = shade(scene, rays, camera.height, threads, pixels)
    value += rng.normal(0.0, noise / 255.0, len(value)).astype(np.float32)
    image = np.clip(value * 255.0, 0, 255).astype(np.uint8).reshape(camera.height, camera.width)
    return image, depth.reshape(camera.height, camera.width)


def point_static_probability(camera: PinholeCamera, points: np.ndarray, flow: np.ndarray, depth: np.ndarray,
                             full_width: int, alpha: float = DEFAULT_ALPHA) -> tuple[np.ndarray, np.ndarray]:
    """(s, valid) for stored-frame ``points`` of frame 1, from ``flow``/``depth`` at ``camera``'s resolution.

    ``full_width`` is the camera's native width: flow is rescaled to full-resolution pixels. A
    point's probability is valid only when it projects inside the image, in front of the camera
    and is not occluded there (its depth agrees with the rendered depth); elsewhere s = 1.
    """
    pix, z, inside = camera.pixels(points)
    col, row = pix[:, 0], pix[:, 1]
    valid = inside.copy()
    seen = depth[row[inside], col[inside]]
    valid[inside] = np.abs(seen - z[inside]) <= np.maximum(0.5, 0.05 * z[inside])
    f = np.zeros((len(points), 2), np.float32)
    f[valid] = flow[row[valid], col[valid]] * (full_width / camera.width)
    s = static_probability(f, alpha)
    s[~valid] = 1.0
    return s, valid
