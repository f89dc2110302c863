"""The training heap policy (fedrsu.common.tuning.memory) and open3d's thread budget (fedrsu.common.tuning.o3d), each in a
fresh interpreter so that the process-wide settings are the ones under test."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

HEAP_PROBE = textwrap.dedent("""
    import json, numpy as np
    from fedrsu.common.tuning import memory
    out = {"policy": memory.reuse_freed_memory()}
    a = np.ones(40 * 2**20 // 8); a.sum(); del a          # 40 MiB: above glibc's largest mmap threshold
    out["free_after_big_free"] = memory.free_heap_bytes()
    out["kept"] = not memory.release_memory(keep_bytes=1 << 40)
    out["free_when_kept"] = memory.free_heap_bytes()
    out["trimmed"] = memory.release_memory()
    out["free_after_trim"] = memory.free_heap_bytes()
    print(json.dumps(out))
""")


def run_probe(code: str, env: dict[str, str] | None = None) -> dict:
    full_env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
    full_env.update(env or {})
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=full_env, timeout=120)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_freed_training_memory_stays_in_the_heap_until_released():
    out = run_probe(HEAP_PROBE)
    if not out["policy"]:
        pytest.skip("this libc has no mallopt")
    assert out["free_after_big_free"] >= 40 * 2**20  # served from the heap, kept there after free
    assert out["kept"] and out["free_when_kept"] >= 40 * 2**20  # below keep_bytes: nothing trimmed
    assert out["trimmed"] and out["free_after_trim"] < 4 * 2**20  # handed back to the OS


THREAD_PROBE = textwrap.dedent("""
    import json, os, torch
    torch.set_num_threads(1)
    mask = sorted(os.sched_getaffinity(0))
    from fedrsu.sceneflow import ops
    from fedrsu.common.tuning.o3d import load_open3d
    load_open3d()  # what importing open3d starts is not the search's pool
    before = len(os.listdir("/proc/self/task"))
    x = torch.randn(2, 4096, 3)
    for _ in range(5):
        ops.knn(x, x, 16)
    print(json.dumps({"new_threads": len(os.listdir("/proc/self/task")) - before,
                      "mask_kept": sorted(os.sched_getaffinity(0)) == mask}))
""")


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs at least 2 CPUs")
def test_open3d_neighbour_search_honours_omp_num_threads():
    free = run_probe(THREAD_PROBE)
    budget = run_probe(THREAD_PROBE, {"OMP_NUM_THREADS": "1"})
    assert free["new_threads"] >= 1  # open3d's TBB pool: a worker per extra CPU
    assert budget["new_threads"] == 0  # a one-CPU actor: neighbour search on its own thread only
    assert free["mask_kept"] and budget["mask_kept"]
