"""One frame of a synthetic scene as an open3d ``RaycastingScene`` plus the ground plane.

The static world (buildings, poles, trees, parked cars) and every tracked actor at frame ``k``
are merged into one triangle mesh; ``tri_object`` maps each triangle back to its object
(0 = static world, ``i + 1`` = track ``i``) so a ray hit tells which object it sampled and,
through that object's pose, where on its surface it landed (camera texture). The ground is the
plane z = 0, intersected analytically: a huge ground quad in the BVH halves open3d's ray rate.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from fedrsu.common.tuning.o3d import load_open3d

from fedrsu.data.sim.geometry import rot_z
from fedrsu.data.sim.traffic import Track
from fedrsu.data.sim.world import ACTOR_MESHES, GROUND, VEHICLE, World

_INVALID = np.uint32(0xFFFFFFFF)


@dataclass
class Hits:
    t: np.ndarray  # distance along each ray (inf = no hit), ground included
    obj: np.ndarray  # object index, -1 = no hit
    material: np.ndarray  # world material id, -1 = no hit
    normal: np.ndarray | None  # world normals of the hit triangles


@dataclass
class ActorMeshes:
    """The local meshes of a sequence's tracks, concatenated once."""

    vertices: np.ndarray  # (V, 3) in each actor's box frame
    triangles: np.ndarray  # (T, 3), indices into ``vertices``
    vertex_owner: np.ndarray  # (V,) track index
    tri_owner: np.ndarray  # (T,) track index

    @classmethod
    def of(cls, tracks: list[Track]) -> "ActorMeshes":
        vs, ts, vo, to, offset = [], [], [], [], 0
        for i, track in enumerate(tracks):
            v, t = ACTOR_MESHES[track.cls](track.size)
            vs.append(v)
            ts.append(t + offset)
            vo.append(np.full(len(v), i, np.int32))
            to.append(np.full(len(t), i, np.int32))
            offset += len(v)
        if not vs:
            z = np.zeros((0, 3))
            return cls(z.astype(np.float32), z.astype(np.int32), np.zeros(0, np.int32), np.zeros(0, np.int32))
        return cls(np.concatenate(vs), np.concatenate(ts), np.concatenate(vo), np.concatenate(to))


@dataclass
class FrameScene:
    raycaster: Any  # open3d.t.geometry.RaycastingScene (open3d is loaded by the first scene built)
    tri_object: np.ndarray  # (T,) 0 = static world, i + 1 = track i
    tri_material: np.ndarray  # (T,) world material id (actors: VEHICLE)
    object_yaw: np.ndarray  # (O,) world-from-object yaw (0 for the world)
    object_translation: np.ndarray  # (O, 3)
    object_albedo: np.ndarray  # (O,) grey level of each actor (the world uses material albedo)

    def cast(self, rays: np.ndarray, threads: int = 1, normals: bool = False) -> Hits:
        """First hits of ``(n, 6)`` float32 rays (origin, direction; ``t`` in units of the direction's length).

        A ray whose first hit is the ground reports ``obj`` 0 with material ``GROUND``.
        """
        out = self.raycaster.cast_rays(load_open3d().core.Tensor.from_numpy(np.ascontiguousarray(rays, dtype=np.float32)), nthreads=threads)
        t = out["t_hit"].numpy()
        prim = out["primitive_ids"].numpy()
        dz, oz = rays[:, 5], rays[:, 2]
        with np.errstate(divide="ignore"):
            t_ground = np.where(dz < 0, -oz / dz, np.inf).astype(np.float32)
        ground = t_ground < t
        mesh = (prim != _INVALID) & ~ground
        safe = np.where(mesh, prim, 0)
        obj = np.where(mesh, self.tri_object[safe], np.where(ground, 0, -1)).astype(np.int32)
        material = np.where(mesh, self.tri_material[safe], np.where(ground, GROUND, -1)).astype(np.int8)
        normal = None
        if normals:
            normal = out["primitive_normals"].numpy()
            normal[ground] = (0.0, 0.0, 1.0)
        return Hits(np.minimum(t, t_ground), obj, material, normal)

    def cast_objects(self, rays: np.ndarray, threads: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sparse hits (ray index, t, object index) of rays whose first hit is not the ground."""
        out = self.raycaster.cast_rays(load_open3d().core.Tensor.from_numpy(np.ascontiguousarray(rays, dtype=np.float32)), nthreads=threads)
        prim = out["primitive_ids"].numpy()
        idx = np.nonzero(prim != _INVALID)[0]
        t = out["t_hit"].numpy()[idx]
        first = rays[idx, 2] + t * rays[idx, 5] >= 0.0  # a hit below z = 0 means the ground came first
        idx, t = idx[first], t[first]
        return idx, t, self.tri_object[prim[idx]]


def build_frame_scene(world: World, tracks: list[Track], meshes: ActorMeshes, k: int, threads: int = 1) -> FrameScene:
    n = len(tracks)
    rot = rot_z(np.array([t.yaws[k] for t in tracks])) if n else np.zeros((0, 3, 3))
    trans = np.array([t.centres[k] for t in tracks]).reshape(n, 3)
    owner = meshes.vertex_owner
    actor_v = np.einsum("nij,nj->ni", rot[owner], meshes.vertices) + trans[owner] if n else meshes.vertices
    wv, wt = world.mesh
    vertices = np.concatenate([wv, actor_v.astype(np.float32)])
    triangles = np.concatenate([wt, meshes.triangles + len(wv)]).astype(np.uint32)
    o3d = load_open3d()
    scene = o3d.t.geometry.RaycastingScene(nthreads=threads)
    scene.add_triangles(o3d.core.Tensor(vertices), o3d.core.Tensor(triangles))
    tri_object = np.concatenate([np.zeros(len(wt), np.int32), meshes.tri_owner + 1])
    tri_material = np.concatenate([world.materials, np.full(len(meshes.triangles), VEHICLE, np.int8)])
    object_yaw = np.array([0.0] + [t.yaws[k] for t in tracks], np.float32)
    object_translation = np.concatenate([np.zeros((1, 3)), trans]).astype(np.float32)
    albedo = np.concatenate([[0.0], [t.albedo for t in tracks]])
    return FrameScene(scene, tri_object, tri_material, object_yaw, object_translation, albedo)
