"""The data of ``bench/gpu.py``: synthetic RSU-SF shards, made where open3d is, read where it is not.

The synthetic generator ray-casts with open3d, which the GPU node lacks, so the shards are
generated here (``python bench/gpu.py --make-data``) and carried to it: ``DIR/<size>/<client>/
<split>.parquet``, the layout of converted shards (``data.source: shards``). ``*.parquet`` is
git-ignored, so name the folder in the device tool's ``carry`` (about 27 MiB for the defaults).

Reading needs pyarrow only: the generator loads open3d only when it builds a scene, so the RSU
client imports without it, and :mod:`fedrsu.sceneflow.ops` searches CPU tensors densely there.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

from fedrsu.catalog import SEEN_RSU_CLIENTS, UNSEEN_RSU_CLIENTS, client_info
from fedrsu.data.shards import shard_path

DEFAULT_DIR = Path(__file__).resolve().parent / "gpu_shards"
FL_SIZE = "smoke"  # 6 training and 3 test pairs per client, <= 2048 points
CENTRAL_SIZE = "small"  # 24 training and 8 test pairs per client, <= 4096 points
CENTRAL_CLIENTS = ("dair_v2x/yizhuang02", "dair_v2x/yizhuang06", "dair_v2x/yizhuang08", "ips300/PC1")
ALL_FL_CLIENTS = tuple(SEEN_RSU_CLIENTS) + tuple(UNSEEN_RSU_CLIENTS)  # the paper's 17 RSU clients
SEED = 0


def open3d_available() -> bool:
    try:
        return importlib.util.find_spec("open3d") is not None
    except (ImportError, ValueError):
        return False


def size_root(data_dir: str | Path, size: str) -> Path:
    return Path(data_dir) / size


def splits(client: str) -> tuple[str, ...]:
    return ("train", "test") if client_info(client).has_gt else ("train",)


def missing(data_dir: str | Path, size: str, clients: tuple[str, ...] | list[str]) -> list[Path]:
    """Shards of ``clients`` at ``size`` not yet under ``data_dir``."""
    root = size_root(data_dir, size)
    return [p for c in clients for s in splits(c) if not (p := shard_path(root, c, s)).exists()]


def make(data_dir: str | Path, plan: dict[str, tuple[str, ...] | list[str]], workers: int | None = None) -> list[Path]:
    """Generate the missing shards of ``plan`` ({size: clients}) under ``data_dir`` (needs open3d)."""
    from fedrsu.data.sim.generate import generate_many, jobs_for

    made: list[Path] = []
    for size, clients in plan.items():
        todo = [j for j in jobs_for(clients, size, SEED, size_root(data_dir, size)) if not j.path.exists()]
        if todo:
            generate_many(todo, workers)
            made += [j.path for j in todo]
    return made


def ensure(data_dir: str | Path, plan: dict[str, tuple[str, ...] | list[str]]) -> list[Path]:
    """The shards of ``plan`` exist after this: generated if open3d is here, else a clear error."""
    absent = [p for size, clients in plan.items() for p in missing(data_dir, size, clients)]
    if not absent:
        return []
    if not open3d_available():
        raise SystemExit(f"bench/gpu.py: {len(absent)} shards missing under {data_dir} (e.g. {absent[0]}) and open3d "
                         "is not installed here to generate them: run `python bench/gpu.py --make-data` where open3d "
                         "is, and carry the folder")
    return make(data_dir, plan)


def folder_mib(data_dir: str | Path) -> float:
    return sum(p.stat().st_size for p in Path(data_dir).rglob("*.parquet")) / 2**20
