"""Pin the server and each client actor to its own bundle of the trial's placement group.

Leaving the bundle index to Ray lets a small server actor land in a client-sized bundle
and leaves the last client actor pending forever; explicit indices make the fit exact.
Bundles are matched by everything they reserve (CPU, GPU, memory), so a server bundle and
a client bundle with the same CPUs but different GPU shares are never confused.
"""
from __future__ import annotations

from dataclasses import dataclass

from ray.util.placement_group import PlacementGroup, get_current_placement_group
from ray.util.scheduling_strategies import PlacementGroupSchedulingStrategy

from actors.resources import ResourceError, TrialResources

MATCHED = ("CPU", "GPU", "memory")  # the resources a bundle is matched by
MEMORY_TOLERANCE = 1024**2  # bytes: Ray may round a bundle's memory


@dataclass(frozen=True)
class Placement:
    group: PlacementGroup
    server_bundle: int
    client_bundles: tuple[int, ...]

    def strategy(self, bundle: int) -> PlacementGroupSchedulingStrategy:
        return PlacementGroupSchedulingStrategy(self.group, placement_group_bundle_index=bundle,
                                                placement_group_capture_child_tasks=True)


def same_bundle(spec: dict[str, float], want: dict[str, float]) -> bool:
    """Whether a placed bundle ``spec`` reserves what ``want`` asks for (CPU, GPU, memory)."""
    for key in MATCHED:
        tol = MEMORY_TOLERANCE if key == "memory" else 1e-6
        if abs(spec.get(key, 0.0) - want.get(key, 0.0)) > tol:
            return False
    return True


def assign_bundles(specs: list[dict[str, float]], res: TrialResources) -> tuple[int, tuple[int, ...]]:
    """The index of the server's bundle and of each client's in the group's bundle ``specs``."""
    used: set[int] = set()

    def take(want: dict[str, float]) -> int:
        for i, spec in enumerate(specs):
            if i not in used and same_bundle(spec, want):
                used.add(i)
                return i
        raise ResourceError(f"placement group {specs} has no free bundle of {want}")

    server = take(res.server_bundle)
    return server, tuple(take(res.client_bundle) for _ in range(res.num_clients))


def current_placement(res: TrialResources) -> Placement | None:
    """The caller's placement group with bundles assigned, or None outside a group."""
    pg = get_current_placement_group()
    if pg is None:
        return None
    server, clients = assign_bundles(pg.bundle_specs, res)
    return Placement(pg, server, clients)
