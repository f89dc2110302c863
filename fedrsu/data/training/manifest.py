"""What a run reads: the shard manifest of a data config (every shard file, its digest and, for a
synthetic shard, its generator recipe), and an example pair drawn as the clients draw one.

The Ray layer turns the manifest into MLflow dataset inputs (``actors.tracking``) and logs the example
as a model's input example, without knowing the shard layout or the generator: that knowledge is here.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fedrsu.config import DataConfig
from fedrsu.data.digests import record_digest, shard_fingerprint
from fedrsu.data.shards import read_shard, shard_path
from fedrsu.data.training.batching import sample_pair
from fedrsu.data.training.sources import EVAL_SPLITS, GENERATOR_VERSION, synthetic_root


@dataclass(frozen=True)
class ShardEntry:
    """One shard a run reads: ``split`` is ``train`` or ``test`` (a client's evaluation split); ``recipe``
    (synthetic shards) names what generates it, so a shard not on this node is still identified."""

    client: str
    split: str
    path: Path
    recipe: dict[str, Any] = field(default_factory=dict)

    @property
    def present(self) -> bool:
        return self.path.exists()

    def digest(self) -> str:
        """The shard's fingerprint (:func:`~fedrsu.data.digests.shard_fingerprint`), or, for a shard this node
        does not hold, the digest of what identifies it (client, split, recipe)."""
        if self.present:
            return shard_fingerprint(self.path)
        return record_digest([self.client, self.split, self.recipe], 16)


@dataclass(frozen=True)
class ShardManifest:
    """Every shard of a run, or (``population``) the recipe of a population of virtual RSUs, whose shards are
    made where and when they are first needed."""

    entries: tuple[ShardEntry, ...] = ()
    population: dict[str, Any] | None = None

    def population_digest(self) -> str:
        return record_digest(self.population, 16)


def _synthetic_entries(cfg: DataConfig, seen: list[str], unseen: list[str]) -> list[ShardEntry]:
    from fedrsu.data.sim.generate import jobs_for

    out = []
    for job in jobs_for(seen + unseen, cfg.synthetic_size, cfg.seed, synthetic_root(cfg)):
        if job.client_id in unseen and job.split == "train":
            continue
        recipe = {"generator": f"fedrsu.synthetic/{GENERATOR_VERSION}", "size": job.size, "seed": job.seed,
                  "pairs": job.n_pairs}
        out.append(ShardEntry(job.client_id, "test" if job.split in EVAL_SPLITS else job.split, job.path, recipe))
    return out


def _converted_entries(cfg: DataConfig, seen: list[str], unseen: list[str]) -> list[ShardEntry]:
    root = Path(cfg.shard_dir).expanduser().resolve()
    out = []
    for cid in seen + unseen:
        if cid in seen:
            out.append(ShardEntry(cid, "train", shard_path(root, cid, "train")))
        test = next((p for p in (shard_path(root, cid, s) for s in EVAL_SPLITS) if p.exists()), None)
        if test is not None:
            out.append(ShardEntry(cid, "test", test))
    return out


def shard_manifest(cfg: DataConfig) -> ShardManifest:
    """The shards ``cfg``'s clients read: training clients' train and test shards, unseen clients' test
    shards (synthetic ones named by their cache path and recipe, converted ones by their path)."""
    if cfg.population is not None:
        from fedrsu.data.training.population import population_recipe

        return ShardManifest(population=population_recipe(cfg))
    seen, unseen = list(cfg.clients), list(cfg.unseen_clients or [])
    entries = _synthetic_entries(cfg, seen, unseen) if cfg.source == "synthetic" else _converted_entries(cfg, seen, unseen)
    return ShardManifest(tuple(entries))


def example_pair(cfg: DataConfig) -> dict[str, np.ndarray] | None:
    """The first test pair of the run's shards on this node, sampled as the clients sample it
    (``data.num_points`` per cloud, centred; seed 0); None when no test shard here can be read."""
    for entry in shard_manifest(cfg).entries:
        if entry.split != "test" or not entry.present:
            continue
        try:
            pairs = read_shard(entry.path).pairs
        except Exception:  # noqa: BLE001 - an example is a convenience; the clients' own reads report bad shards
            continue
        if pairs:
            return sample_pair(pairs[0], cfg.num_points, np.random.default_rng(0))
    return None
