"""A virtual RSU's pairs (``data.population``): generated on first use, read lazily.

Nothing happens for a configured client until one of its pairs is needed: then its split is
synthesised with its profile's sensors, mounted with its own jitter, in a world and traffic of
its own (the data seed is hashed with its id) into the node's synthetic cache as a memory-mapped shard
(:mod:`fedrsu.data.mapped`), and each pair is decoded when asked for. The number of pairs is
known from the config, so planning a round (``len``) touches no file.
"""
from __future__ import annotations

import bisect
from itertools import accumulate
from pathlib import Path
from typing import Sequence

from fedrsu.catalog import client_info
from fedrsu.config import DataConfig
from fedrsu.common.configtools import to_dict
from fedrsu.data.mapped import MappedShard, PairView, open_mapped_shard, write_mapped_shard
from fedrsu.data.pairs import ScenePair
from fedrsu.data.shards import ShardError
from fedrsu.data.sim.generate import GENERATOR_VERSION, Job, shard_meta
from fedrsu.data.sim.synthetic import synthesize_pairs
from fedrsu.data.training.sources import check_synthetic_size, synthetic_root
from fedrsu.common.seeding import stable_seed

__all__ = ["PopulationPairs", "chain_pairs", "client_seed", "ensure_population_shard", "population_pairs", "population_recipe",
           "population_shard_path"]

STATIC_COLUMNS = ("static_prob", "static_valid")


def _split(cfg: DataConfig, client_id: str, split: str) -> tuple[str, int]:
    """(profile, pairs) of ``client_id``'s ``split``."""
    info = client_info(client_id, cfg.population)
    if split == "train":
        return info.profile, cfg.population.train_pairs
    if split == "test" and info.has_gt:
        return info.profile, cfg.population.test_pairs
    raise ValueError(f"population client '{client_id}' (profile {info.profile}) has no '{split}' split")


def client_seed(cfg: DataConfig, client_id: str) -> int:
    """The data seed of one virtual RSU's scenes (its world and traffic)."""
    return stable_seed("population-data", cfg.seed, client_id) % 2**32


def population_shard_path(cfg: DataConfig, client_id: str, split: str) -> Path:
    profile, n = _split(cfg, client_id, split)
    return synthetic_root(cfg) / client_id / f"{profile.replace('/', '.')}-{split}{n}.arrow"


def ensure_population_shard(cfg: DataConfig, client_id: str, split: str) -> Path:
    """Generate ``client_id``'s ``split`` into the cache unless it is there; return its path."""
    path = population_shard_path(cfg, client_id, split)
    if not path.exists():
        check_synthetic_size(cfg)
        profile, n = _split(cfg, client_id, split)
        job = Job(profile, split, n, client_seed(cfg, client_id), cfg.synthetic_size, str(path.parent))
        pairs = synthesize_pairs(profile, split, n, seed=job.seed, size=job.size, rsu=client_id)
        write_mapped_shard(path, pairs, client=client_id, split=split, meta={**shard_meta(job, pairs), "profile": profile})
    return path


class PopulationPairs(PairView):
    """One virtual RSU's split: its length from the config; the first pair asked for generates
    (or finds) and maps the shard, each pair is decoded when asked for."""

    def __init__(self, cfg: DataConfig, client_id: str, split: str, keep_static: bool = True):
        self.cfg, self.client_id, self.split = cfg, client_id, split
        self.drop = () if keep_static else STATIC_COLUMNS
        self.shard: MappedShard | None = None
        super().__init__(self._pair, range(_split(cfg, client_id, split)[1]))

    def open(self) -> MappedShard:
        if self.shard is None:
            shard = open_mapped_shard(ensure_population_shard(self.cfg, self.client_id, self.split), self.drop)
            if len(shard) != len(self._indices) or shard.client != self.client_id:
                raise ShardError(shard.path, f"holds {len(shard)} pairs of client '{shard.client}', expected "
                                             f"{len(self._indices)} of '{self.client_id}'; delete it to regenerate it")
            self.shard = shard
        return self.shard

    def _pair(self, row: int) -> ScenePair:
        pair = self.open().pair(row)
        if self.split == "test" and pair.flow is None:
            raise ShardError(self.shard.path, "evaluation split has no ground-truth flow", row=row, column="flow")
        return pair

    def __getstate__(self) -> dict:
        return {**self.__dict__, "shard": None, "_decode": None}  # a mapping does not travel; reopened on use

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._decode = self._pair


def chain_pairs(parts: list[PopulationPairs]) -> Sequence[ScenePair]:
    """Several clients' pairs as one sequence (Central's pooled client), still decoded on access."""
    if len(parts) <= 1:
        return parts[0] if parts else []
    starts = list(accumulate(len(p) for p in parts))

    def decode(i: int) -> ScenePair:
        k = bisect.bisect_right(starts, i)
        return parts[k][i - (starts[k - 1] if k else 0)]

    return PairView(decode, range(starts[-1]))


def population_recipe(cfg: DataConfig) -> dict:
    """What a population's data is made of, as one JSON-able record (a run's one dataset input
    instead of one per client): generator, size, data seed and the population config."""
    return {"generator": f"fedrsu.synthetic/{GENERATOR_VERSION}", "size": cfg.synthetic_size, "seed": cfg.seed,
            "population": to_dict(cfg.population)}


def population_pairs(cfg: DataConfig, client_id: str, split: str, keep_static: bool = True) -> PopulationPairs:
    return PopulationPairs(cfg, client_id, split, keep_static)
