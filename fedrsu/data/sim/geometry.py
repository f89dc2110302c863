"""Rigid transforms, yaw-only 3D boxes and small triangle meshes for the synthetic RSU-SF.

Boxes follow the labelling convention of roadside datasets (DAIR-V2X, paper Sec. IV-A):
a centre at mid-height, a size (length, width, height) and a yaw about the vertical axis.
Meshes are plain numpy ``(vertices (V,3) float32, triangles (T,3) int32)`` pairs, so a frame's
scene is one concatenation that open3d's ``RaycastingScene`` takes in a single call.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

Mesh = tuple[np.ndarray, np.ndarray]


def rot_z(yaw: float | np.ndarray) -> np.ndarray:
    """Rotation(s) about +z; a (…,) array of angles gives (…, 3, 3)."""
    yaw = np.asarray(yaw, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def rot_y(pitch: float) -> np.ndarray:
    """Rotation about +y; a positive angle tilts the +x axis downwards (sensor pitch)."""
    c, s = np.cos(pitch), np.sin(pitch)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def se3(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rotation
    m[:3, 3] = translation
    return m


def rotate(points: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """``points @ rotation.T`` without BLAS (whose thread pool stalls on a busy machine)."""
    return np.einsum("ij,nj->ni", rotation.astype(points.dtype), points)


def apply(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    return rotate(points, transform[:3, :3]) + transform[:3, 3].astype(points.dtype)


def inverse(transform: np.ndarray) -> np.ndarray:
    r = transform[:3, :3]
    return se3(r.T, -r.T @ transform[:3, 3])


@dataclass(frozen=True)
class Box:
    """A yaw-only 3D box: ``centre`` at mid-height, ``size`` = (length, width, height)."""

    centre: tuple[float, float, float]
    size: tuple[float, float, float]
    yaw: float

    def pose(self) -> np.ndarray:
        return se3(rot_z(self.yaw), np.asarray(self.centre))

    def contains(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Points inside the box enlarged by the relative ``margin`` (0.2 = 20 % larger)."""
        local = rotate(points - np.asarray(self.centre), rot_z(-self.yaw))
        half = np.asarray(self.size) * (1.0 + margin) / 2.0
        return np.all(np.abs(local) <= half, axis=1)


def points_in_boxes(points: np.ndarray, boxes: list[Box], margin: float = 0.0) -> np.ndarray:
    """Index of the first box (enlarged by ``margin``) containing each point, -1 for none.

    Points are sorted by x once; each box only tests the points within its x extent.
    """
    owner = np.full(len(points), -1, np.int32)
    if not len(points) or not boxes:
        return owner
    order = np.argsort(points[:, 0], kind="stable")
    xs = points[order, 0]
    for i, box in enumerate(boxes):
        reach = 0.5 * np.hypot(box.size[0], box.size[1]) * (1.0 + margin)
        lo, hi = np.searchsorted(xs, [box.centre[0] - reach, box.centre[0] + reach])
        if lo == hi:
            continue
        cand = order[lo:hi]
        cand = cand[owner[cand] < 0]
        owner[cand[box.contains(points[cand], margin)]] = i
    return owner


def box_mesh(size: tuple[float, float, float], bottom: float = 0.0) -> Mesh:
    """A box centred on x/y at the origin, spanning z in [bottom, bottom + height]."""
    l, w, h = size
    x = np.array([-l, l]) / 2
    y = np.array([-w, w]) / 2
    z = np.array([bottom, bottom + h])
    v = np.array([[x[i], y[j], z[k]] for k in (0, 1) for j in (0, 1) for i in (0, 1)], dtype=np.float32)
    # vertex index = i + 2 j + 4 k; two triangles per face, outward winding
    t = np.array([
        [0, 2, 1], [1, 2, 3],  # bottom
        [4, 5, 6], [5, 7, 6],  # top
        [0, 1, 4], [1, 5, 4],  # -y
        [2, 6, 3], [3, 6, 7],  # +y
        [0, 4, 2], [2, 4, 6],  # -x
        [1, 3, 5], [3, 7, 5],  # +x
    ], dtype=np.int32)
    return v, t


def prism_mesh(radius: float, height: float, sides: int = 8, bottom: float = 0.0) -> Mesh:
    """A closed vertical ``sides``-gon prism (a cylinder stand-in for pedestrians, poles, trunks)."""
    a = np.arange(sides) * (2 * np.pi / sides)
    ring = np.stack([radius * np.cos(a), radius * np.sin(a)], 1)
    lo = np.column_stack([ring, np.full(sides, bottom)])
    hi = np.column_stack([ring, np.full(sides, bottom + height)])
    centres = np.array([[0, 0, bottom], [0, 0, bottom + height]])
    v = np.concatenate([lo, hi, centres]).astype(np.float32)
    i = np.arange(sides)
    j = (i + 1) % sides
    side = np.concatenate([np.stack([i, j, i + sides], 1), np.stack([j, j + sides, i + sides], 1)])
    caps = np.concatenate([np.stack([np.full(sides, 2 * sides), j, i], 1),
                           np.stack([np.full(sides, 2 * sides + 1), i + sides, j + sides], 1)])
    return v, np.concatenate([side, caps]).astype(np.int32)


def merge_meshes(parts: list[Mesh]) -> Mesh:
    verts, tris, offset = [], [], 0
    for v, t in parts:
        verts.append(v)
        tris.append(t + offset)
        offset += len(v)
    if not verts:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32)
    return np.concatenate(verts).astype(np.float32), np.concatenate(tris).astype(np.int32)


def transform_mesh(mesh: Mesh, transform: np.ndarray) -> Mesh:
    return apply(transform, mesh[0]).astype(np.float32), mesh[1]
