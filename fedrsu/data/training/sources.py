"""Where a client's pairs come from: converted shards, or the synthetic generator.

A client opens its own data where it runs (paper Sec. III: raw points never leave the
RSU). For synthetic RSU-SF it generates its shard from (client, seed, size) into a local
cache the first time and reads it back through the validating shard reader after that.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from fedrsu.config import DataConfig
from fedrsu.data.pairs import ScenePair
from fedrsu.data.shards import NoTrainingPairsError, ShardError, read_shard, shard_path
from fedrsu.data.sim import synthetic
from fedrsu.data.sim.generate import GENERATOR_VERSION, Job, generate_many, jobs_for, run_job

__all__ = ["GENERATOR_VERSION", "ClientData", "client_shard_paths", "ensure_synthetic_dataset", "ensure_synthetic_shards",
           "load_client_data", "load_pooled_data", "synthetic_root"]

EVAL_SPLITS = ("test", "val")


@dataclass
class ClientData:
    client_id: str
    train: list[ScenePair]
    test: list[ScenePair]

    @property
    def num_train(self) -> int:
        return len(self.train)


def default_cache_dir() -> Path:
    return Path(os.environ.get("FEDRSU_CACHE", Path.home() / ".cache" / "fedrsu")).expanduser().resolve()


def synthetic_root(cfg: DataConfig) -> Path:
    base = Path(cfg.cache_dir).expanduser().resolve() if cfg.cache_dir else default_cache_dir()
    return base / "synthetic" / GENERATOR_VERSION / cfg.synthetic_size / f"seed{cfg.seed}"


def check_synthetic_size(cfg: DataConfig) -> None:
    if cfg.synthetic_size not in synthetic.SIZES:
        from fedrsu.common.configtools import ConfigError

        raise ConfigError("data.synthetic_size", f"unknown size '{cfg.synthetic_size}'; known: {sorted(synthetic.SIZES)}")


def ensure_synthetic_shards(cfg: DataConfig, client_id: str) -> dict[str, Path]:
    """Generate (once, in this process) and return the shard paths of ``client_id``'s synthetic splits.

    This is how a client actor gets its data: born where the client runs, cached on that node.
    """
    check_synthetic_size(cfg)
    paths = {}
    for job in jobs_for([client_id], cfg.synthetic_size, cfg.seed, synthetic_root(cfg)):
        if not job.path.exists():
            run_job(job)
        paths[job.split] = job.path
    return paths


def ensure_synthetic_dataset(cfg: DataConfig, client_ids: list[str] | tuple[str, ...], workers: int | None = None) -> list[Job]:
    """Generate every missing synthetic shard of ``client_ids`` in parallel (a driver-side warm-up)."""
    check_synthetic_size(cfg)
    jobs = jobs_for(client_ids, cfg.synthetic_size, cfg.seed, synthetic_root(cfg))
    generate_many(jobs, workers)
    return jobs


def client_shard_paths(cfg: DataConfig, client_id: str, need_train: bool = True) -> dict[str, Path]:
    """Paths of ``client_id``'s splits ("train", and "test" if it has one); an evaluation-only
    client (``need_train=False``) needs no training shard."""
    if cfg.source == "synthetic":
        return ensure_synthetic_shards(cfg, client_id)
    root = Path(cfg.shard_dir).expanduser().resolve()
    paths = {}
    train = shard_path(root, client_id, "train")
    if train.exists():
        paths["train"] = train
    elif need_train:
        raise ShardError(train, f"training shard of client '{client_id}' not found (data.shard_dir={cfg.shard_dir})")
    for split in EVAL_SPLITS:
        p = shard_path(root, client_id, split)
        if p.exists():
            paths["test"] = p
            break
    return paths


def load_client_data(cfg: DataConfig, client_id: str, need_train: bool = True) -> ClientData:
    """Read (and validate) one client's training and evaluation pairs.

    With ``need_train`` (a client that trains), a training shard without a pair raises
    :class:`NoTrainingPairsError` naming the client and the file; an evaluation-only client
    (``need_train=False``) does not read its training split.
    """
    paths = client_shard_paths(cfg, client_id, need_train)
    train = read_shard(paths["train"]).pairs if need_train else []
    if need_train and not train:
        raise NoTrainingPairsError(
            paths["train"], client_id,
            f"client '{client_id}' has no training pairs (the training shard has 0 rows), so it cannot train; "
            f"re-convert its data, or move it from data.clients to data.unseen_clients (evaluation only)")
    test = read_shard(paths["test"]).pairs if "test" in paths else []
    for pair in test:
        if pair.flow is None:
            raise ShardError(paths["test"], "evaluation split has no ground-truth flow", column="flow")
    return ClientData(client_id=client_id, train=train, test=test)


def load_pooled_data(cfg: DataConfig, client_ids: tuple[str, ...] | list[str], pooled_id: str = "central") -> ClientData:
    """All listed clients' training pairs in one dataset (central learning baseline)."""
    train: list[ScenePair] = []
    for cid in client_ids:
        for pair in load_client_data(cfg, cid).train:
            pair.meta["client"] = cid
            train.append(pair)
    return ClientData(client_id=pooled_id, train=train, test=[])
