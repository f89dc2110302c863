"""Pin the server and each client actor to its own bundle of the trial's placement group.

Leaving the bundle index to Ray lets a small server actor land in a client-sized bundle
and leaves the last client actor pending forever; explicit indices make the fit exact.
"""
from __future__ import annotations

from dataclasses import dataclass

from ray.util.placement_group import PlacementGroup, get_current_placement_group
from ray.util.scheduling_strategies import PlacementGroupSchedulingStrategy

from actors.resources import ResourceError, TrialResources


@dataclass(frozen=True)
class Placement:
    group: PlacementGroup
    server_bundle: int
    client_bundles: tuple[int, ...]

    def strategy(self, bundle: int) -> PlacementGroupSchedulingStrategy:
        return PlacementGroupSchedulingStrategy(self.group, placement_group_bundle_index=bundle,
                                                placement_group_capture_child_tasks=True)


def assign_bundles(specs: list[dict[str, float]], res: TrialResources) -> tuple[int, tuple[int, ...]]:
    used: set[int] = set()

    def take(cpus: float) -> int:
        for i, spec in enumerate(specs):
            if i not in used and abs(spec.get("CPU", 0.0) - cpus) < 1e-6:
                used.add(i)
                return i
        raise ResourceError(f"placement group {specs} has no free bundle of {cpus:g} CPU")

    server = take(res.server_cpus)
    return server, tuple(take(res.client_cpus) for _ in range(res.num_clients))


def current_placement(res: TrialResources) -> Placement | None:
    """The caller's placement group with bundles assigned, or None outside a group."""
    pg = get_current_placement_group()
    if pg is None:
        return None
    server, clients = assign_bundles(pg.bundle_specs, res)
    return Placement(pg, server, clients)
