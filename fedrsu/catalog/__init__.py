"""The RSU-SF client catalogue: names, order and roles of the 21 clients; imports only ``fedrsu.common``.

Order and names follow the paper's Table 1 and the reference implementation's registry
(``datasets/__init__.py``): DAIR-V2X yizhuang02/06/08/09/10/13/16 (clients 0-6), LUMPI
client0-4 (7-11), IPS300+ PC1-2 (12-13), Campus rsu1-3 (14-16, held out as unseen
clients) and four DAIR-V2X vehicle clients (17-20). A client id is
``"<dataset>/<client>"``, mirroring the released layout ``<root>/<client>/<split>``.

Populations of virtual RSUs beyond the catalogue (``pop/00042``, each with one of these
clients' sensor profiles) are in :mod:`fedrsu.catalog.population`; :func:`client_info` resolves
their ids given the population.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

from fedrsu.catalog import population as _pop


@dataclass(frozen=True)
class ClientInfo:
    index: int  # paper Table 1 client index
    dataset: str  # dair_v2x | lumpi | ips300 | campus | vehicle
    name: str  # directory name in the released dataset
    scenario: str  # crossroads | busy_intersection | campus_roadside
    has_gt: bool  # evaluation splits with ground-truth flow exist
    camera: bool  # image modality available (multi-modal loss possible)
    vehicle: bool = False
    profile: str | None = None  # a virtual RSU's catalogue profile (its sensors); None for a catalogue client

    @property
    def client_id(self) -> str:
        return f"{self.dataset}/{self.name}"


def _build() -> tuple[ClientInfo, ...]:
    rows: list[ClientInfo] = []
    for name in ("yizhuang02", "yizhuang06", "yizhuang08", "yizhuang09", "yizhuang10", "yizhuang13", "yizhuang16"):
        rows.append(ClientInfo(len(rows), "dair_v2x", name, "crossroads", has_gt=True, camera=True))
    for i in range(5):
        rows.append(ClientInfo(len(rows), "lumpi", f"client{i}", "busy_intersection", has_gt=False, camera=False))
    for name in ("PC1", "PC2"):
        rows.append(ClientInfo(len(rows), "ips300", name, "busy_intersection", has_gt=True, camera=False))
    for name in ("rsu1", "rsu2", "rsu3"):
        rows.append(ClientInfo(len(rows), "campus", name, "campus_roadside", has_gt=True, camera=True))
    for name in ("yizhuang06", "yizhuang09", "yizhuang10", "yizhuang16"):
        rows.append(ClientInfo(len(rows), "vehicle", name, "crossroads", has_gt=False, camera=False, vehicle=True))
    return tuple(rows)


CLIENTS: tuple[ClientInfo, ...] = _build()
BY_ID: dict[str, ClientInfo] = {c.client_id: c for c in CLIENTS}
ALL_CLIENT_IDS: tuple[str, ...] = tuple(BY_ID)
RSU_CLIENTS: tuple[str, ...] = tuple(c.client_id for c in CLIENTS if not c.vehicle)
UNSEEN_RSU_CLIENTS: tuple[str, ...] = tuple(c.client_id for c in CLIENTS if c.dataset == "campus")
SEEN_RSU_CLIENTS: tuple[str, ...] = tuple(c for c in RSU_CLIENTS if c not in UNSEEN_RSU_CLIENTS)
DAIR_CLIENTS: tuple[str, ...] = tuple(c.client_id for c in CLIENTS if c.dataset == "dair_v2x")
VEHICLE_CLIENTS: tuple[str, ...] = tuple(c.client_id for c in CLIENTS if c.vehicle)


def client_info(client_id: str, population: _pop.PopulationLike | None = None) -> ClientInfo:
    """The catalogue entry of ``client_id``; a virtual RSU of ``population`` gets its profile's
    entry (sensors, camera, ground truth) under its own id, its population index as ``index``."""
    if population is not None and _pop.is_population_id(client_id):  # profile_of: error outside the population
        profile = BY_ID[_pop.profile_of(population, client_id)]
        return replace(profile, index=_pop.parse_id(client_id)[1], dataset=client_id.split("/")[0],
                       name=client_id.split("/", 1)[1], profile=profile.client_id)
    try:
        return BY_ID[client_id]
    except KeyError:
        where = "a population client needs its population (data.population)" if _pop.is_population_id(client_id) \
            else f"known: {', '.join(ALL_CLIENT_IDS)}"
        raise KeyError(f"unknown RSU-SF client '{client_id}'; {where}") from None


def check_client_ids(ids: tuple[str, ...] | list[str], key: str, population_ids: bool = True) -> None:
    """Raise ConfigError naming ``key`` for an unknown or duplicated client id. A well-formed
    population id (``pop/00042``, ``pop/u0003``) passes unless ``population_ids`` is False."""
    from fedrsu.common.configtools import ConfigError

    seen: set[str] = set()
    for cid in ids:
        if cid not in BY_ID and not (population_ids and _pop.is_population_id(cid)):
            extra = " or a population id (pop/00042, pop/u0003)" if population_ids else ""
            raise ConfigError(key, f"unknown client '{cid}'; known clients: {', '.join(ALL_CLIENT_IDS)}{extra}")
        if cid in seen:
            raise ConfigError(key, f"client '{cid}' is listed twice")
        seen.add(cid)
