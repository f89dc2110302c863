"""Shared fixtures: an isolated synthetic-data cache, tiny configs, one small local Ray."""
from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

import pytest

from fedrsu.config import ExperimentConfig, config_from_dict
from fedrsu.common.configtools import deep_merge

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # test support shared with the benches: ``bench.tools`` (e.g. actor_reuse)
    sys.path.append(str(REPO))

TINY_CLIENTS = ["dair_v2x/yizhuang02", "dair_v2x/yizhuang06", "ips300/PC1"]
TINY_UNSEEN = ["campus/rsu1"]


@pytest.fixture(scope="session", autouse=True)
def synthetic_cache(tmp_path_factory) -> str:
    """Every test (and every Ray worker started from it) generates shards into one temp cache, shared by the
    pytest-xdist workers of a run (a shard is written to a temp file and renamed: concurrent writers of the
    same shard write the same bytes)."""
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # the run's base, above each worker's own
    path = root / "fedrsu_cache"
    path.mkdir(exist_ok=True)
    os.environ["FEDRSU_CACHE"] = str(path)
    return str(path)


def tiny_config_dict(**sections: Any) -> dict[str, Any]:
    base = {
        "data": {"clients": TINY_CLIENTS, "unseen_clients": TINY_UNSEEN, "num_points": 256, "synthetic_size": "smoke"},
        "model": {"backbone": "flownet3d", "preset": "tiny"},
        "train": {"batch_size": 2},
        "fl": {"rounds": 2},
        "runtime": {"torch_threads": 1},
    }
    return deep_merge(base, sections)


def tiny_config(**sections: Any) -> ExperimentConfig:
    return config_from_dict(tiny_config_dict(**sections))


def write_grid(path: Path, axes: dict, name: str = "t", experiment: str = "fedrsu-test", **base_sections: Any) -> Path:
    """A grid file over the tiny config: ``axes`` as its grid, ``base_sections`` merged into its base
    (``runtime`` replaces the tiny one instead of merging)."""
    import yaml

    runtime = base_sections.pop("runtime", None)
    base = tiny_config_dict(**base_sections)
    base.pop("runtime")
    if runtime:
        base["runtime"] = runtime
    path.write_text(yaml.safe_dump({"name": name, "experiment": experiment, "base": base, "grid": axes}))
    return path


@pytest.fixture(scope="session")
def ray_local():
    """One small local Ray for the whole session (2 CPUs, capped object store), as a local sweep starts it:
    on 127.0.0.1, with token authentication (``actors.local_ray``)."""
    ray = pytest.importorskip("ray")
    if not ray.is_initialized():
        from actors.local_ray import init_local_ray

        init_local_ray(num_cpus=2, include_dashboard=False, object_store_memory=200 * 1024**2, log_to_driver=False)
    yield ray
    ray.shutdown()



def pytest_collection_modifyitems(config, items):
    """The modules with slow tests first (the most slow tests first; each module's own order, and the order of
    modules with as many, kept): pytest-xdist hands tests out in this order, so the long Ray, Tune and subprocess
    tests start early on both workers and the short ones fill the end, instead of one worker finishing a long test
    alone while the other idles. Whole modules move, so a module-scoped fixture is still set up once per worker."""
    slow: dict[str, int] = {}
    for item in items:
        module = item.nodeid.split("::", 1)[0]
        slow[module] = slow.get(module, 0) + (item.get_closest_marker("slow") is not None)
    items.sort(key=lambda item: -slow[item.nodeid.split("::", 1)[0]])
