"""Shared fixtures: an isolated synthetic-data cache, tiny configs, one small local Ray."""
from __future__ import annotations

import io
import os
import sys
from contextlib import redirect_stdout
from dataclasses import dataclass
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


@pytest.fixture(scope="session")
def ray_local_join(ray_local) -> dict[str, Any]:
    """How a sweep subprocess joins the session's local Ray instead of starting and stopping one of its own (when
    what it tests is the sweep, not a local Ray's start): ``--address`` of its GCS, and the environment to run it in
    (Ray's cluster switch off, ``actors.local_ray.loopback_env``: without it Ray rewrites 127.0.0.1 to the LAN
    address and never reaches a GCS that listens on loopback only; the token is the session Ray's, with
    ``RAY_AUTH_MODE=token`` inherited)."""
    from actors.local_ray import loopback_env

    return {"address": ["--address", ray_local.get_runtime_context().gcs_address], "env": {**os.environ, **loopback_env()}}


@dataclass(frozen=True)
class FinishedSweep:
    """A finished sweep run through the CLI: what its ``run_sweep`` returned, what it printed, its project dir."""

    result: Any  # actors.sweep_driver.SweepResult
    out: str
    project: Path


CLI_SWEEP_GROUP = "cli_sweep"  # the xdist group of cli_sweep's readers: one worker runs the sweep, once


@pytest.fixture(scope="session")
def cli_sweep(ray_local, tmp_path_factory) -> FinishedSweep:
    """One real two-trial sweep through ``python -m fedrsu.sweep``'s ``main`` (FedAvg and Local, 2 rounds of
    partial participation, 128 points, both trials at once, ``--register-model mm-sweep``), for the tests that only
    read it (tests/test_sweep.py, tests/test_mlflow_models.py); mark them ``xdist_group(CLI_SWEEP_GROUP)``, or each
    worker runs it again. Its ``SweepResult`` is recorded from the real ``run_sweep`` the CLI calls."""
    from actors import sweep_driver
    from fedrsu.sweep import main

    project = tmp_path_factory.mktemp("cli_sweep")
    grid = write_grid(project / "g.yaml", {"fl.algorithm": ["fedavg", "local"]}, name="mm", experiment="fedrsu-mm",
                      fl={"rounds": 2, "participation": 0.67}, data={"num_points": 128}, train={"max_local_steps": 1},
                      eval={"max_pairs": 1}, runtime={"client_cpus": 0.2})
    real, results = sweep_driver.run_sweep, []

    def recorded(*args: Any, **kwargs: Any):
        results.append(real(*args, **kwargs))
        return results[-1]

    out = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, redirect_stdout(out):
        mp.setattr(sweep_driver, "run_sweep", recorded)
        status = main(["--grid", str(grid), "--project-dir", str(project), "--max-concurrent", "2",
                       "--progress-interval", "1", "--register-model", "mm-sweep"])
    assert status == 0 and len(results) == 1, out.getvalue()[-4000:]
    return FinishedSweep(results[0], out.getvalue(), project)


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
