"""Populations of virtual RSUs: stable ids, each with one of the 21 RSU-SF sensor profiles.

A population (``data.population``) has ``count`` training RSUs ``pop/00000`` ... and ``unseen``
held-out RSUs ``pop/u0000`` ... (evaluation only). Each id draws its profile (a catalogue client
id whose sensors, camera and ground truth it has) from the configured mix by a hash of
(population seed, id): the same config gives the same ids and profiles, and growing ``count``
keeps every existing id's profile. The evaluation subset is the ``eval_clients`` seen RSUs with
ground truth of lowest hash rank (a seeded bottom-k sample, mostly stable as ``count`` grows).
"""
from __future__ import annotations

import bisect
import functools
import re
from itertools import accumulate
from typing import Mapping, Protocol

from fedrsu.common.seeding import stable_seed

PREFIX = "pop/"
SEEN_DIGITS, UNSEEN_DIGITS = 5, 4
MAX_COUNT, MAX_UNSEEN = 10 ** SEEN_DIGITS, 10 ** UNSEEN_DIGITS
_ID = re.compile(r"pop/(u?)(\d+)")


class PopulationLike(Protocol):
    """What these functions read of ``fedrsu.config.PopulationConfig``."""

    count: int
    unseen: int
    profiles: Mapping[str, float]
    unseen_profiles: Mapping[str, float]
    eval_clients: int | None
    seed: int


def seen_id(index: int) -> str:
    return f"{PREFIX}{index:0{SEEN_DIGITS}d}"


def unseen_id(index: int) -> str:
    return f"{PREFIX}u{index:0{UNSEEN_DIGITS}d}"


def parse_id(client_id: str) -> tuple[bool, int] | None:
    """``(unseen, index)`` of a well-formed population id, else None."""
    m = _ID.fullmatch(client_id)
    if m is None or len(m.group(2)) != (UNSEEN_DIGITS if m.group(1) else SEEN_DIGITS):
        return None
    return bool(m.group(1)), int(m.group(2))


def is_population_id(client_id: str) -> bool:
    return parse_id(client_id) is not None


def seen_ids(pop: PopulationLike) -> tuple[str, ...]:
    return tuple(seen_id(i) for i in range(pop.count))


def unseen_ids(pop: PopulationLike) -> tuple[str, ...]:
    return tuple(unseen_id(i) for i in range(pop.unseen))


def holds(pop: PopulationLike, client_id: str) -> bool:
    parsed = parse_id(client_id)
    return parsed is not None and parsed[1] < (pop.unseen if parsed[0] else pop.count)


def _unit(*parts: object) -> float:
    """A uniform draw in [0, 1) from a hash of ``parts``."""
    return (stable_seed(*parts) >> 11) / float(1 << 53)


@functools.lru_cache(maxsize=64)
def _cumulative(mix: tuple[tuple[str, float], ...]) -> tuple[tuple[str, ...], tuple[float, ...]]:
    names = tuple(sorted(n for n, w in mix if w > 0))  # sorted: the YAML's key order does not matter
    weights = dict(mix)
    return names, tuple(accumulate(weights[n] for n in names))


def _pick(mix: Mapping[str, float], u: float) -> str:
    names, cum = _cumulative(tuple(mix.items()))
    return names[min(bisect.bisect_right(cum, u * cum[-1]), len(names) - 1)]


def profile_of(pop: PopulationLike, client_id: str) -> str:
    """The catalogue client whose sensor profile the virtual RSU ``client_id`` has."""
    parsed = parse_id(client_id)
    if parsed is None or parsed[1] >= (pop.unseen if parsed[0] else pop.count):
        raise KeyError(f"'{client_id}' is not a client of this population "
                       f"({pop.count} seen: {seen_id(0)}..{seen_id(pop.count - 1)}, {pop.unseen} unseen)")
    unseen, index = parsed
    mix = pop.unseen_profiles if unseen else pop.profiles
    return _pick(mix, _unit("population-profile", pop.seed, "unseen" if unseen else "seen", index))


def eval_subset(pop: PopulationLike, candidates: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """The ``eval_clients`` of ``candidates`` (every one if None) of lowest seeded hash rank, in id order."""
    if pop.eval_clients is None or pop.eval_clients >= len(candidates):
        return tuple(candidates)
    ranked = sorted(candidates, key=lambda c: stable_seed("population-eval", pop.seed, c))
    return tuple(sorted(ranked[: pop.eval_clients]))
