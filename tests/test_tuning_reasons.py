"""Is each trick of :mod:`fedrsu.common.tuning` still needed? One test per trick, each measuring the
cost the trick works around in a fresh interpreter (no fedrsu tuning applied) and failing, with
the module that can go, once the libraries no longer have that cost. The guard tests (the trick
still works) are ``tests/test_optim.py``, ``tests/test_actor_imports.py`` and
``tests/test_memory.py``; ``fedrsu/common/tuning/__init__.py`` is the index."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest


def probe(code: str, *args: str, env: dict[str, str] | None = None) -> dict:
    """Run ``code`` (``sys.argv[1:]`` = ``args``) in a fresh interpreter without the caller's
    ``OMP_NUM_THREADS``; its last stdout line is a JSON object."""
    full_env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
    full_env.update(env or {})
    res = subprocess.run([sys.executable, "-c", textwrap.dedent(code), *args], capture_output=True, text=True,
                         env=full_env, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


OPTIM = """
    import json, sys, torch
    phases = {}
    p = torch.nn.Parameter(torch.ones(3))
    phases["import"] = "torch._dynamo" in sys.modules
    opt = torch.optim.Adam([p], lr=0.1)
    phases["construct"] = "torch._dynamo" in sys.modules
    opt.zero_grad()
    (p * 2).sum().backward()
    phases["zero_grad"] = "torch._dynamo" in sys.modules
    opt.step()
    phases["step"] = "torch._dynamo" in sys.modules
    print(json.dumps(phases))
"""


def test_torch_optim_still_imports_the_compiler_stack():
    """fedrsu.common.tuning.optim exists because torch.optim pulls torch._dynamo into every training
    process (~1-1.5 s CPU, ~60 MiB). The probe notes the first phase of an Adam step that does."""
    got = probe(OPTIM)
    assert not got["import"], "torch._dynamo is imported by `import torch` itself: fedrsu.common.tuning.optim no longer saves it"
    assert got["step"], ("torch.optim no longer imports torch._dynamo (Adam construction, zero_grad, step()): "
                         f"{got}; fedrsu.common.tuning.optim can go (use torch.optim in fedrsu.fl.local)")


VIEWER = """
    import json, sys
    import open3d
    print(json.dumps({m: m in sys.modules for m in ("dash", "plotly", "flask", "IPython")}))
"""


def test_plain_open3d_import_still_loads_the_web_viewer():
    """fedrsu.common.tuning.o3d defers open3d's Plotly/Dash viewer (~0.35 s, ~25 MiB per process)."""
    got = probe(VIEWER)
    assert got["dash"] or got["plotly"], (f"`import open3d` no longer loads Dash/Plotly ({got}): the viewer proxy of "
                                          "fedrsu.common.tuning.o3d can go")


POOL = """
    import json, os, sys
    import numpy as np
    if sys.argv[1:] == ["narrowed"]:
        from fedrsu.common.tuning.o3d import load_open3d
        o3c = load_open3d().core
    else:
        import open3d
        o3c = open3d.core
    before = len(os.listdir("/proc/self/task"))
    x = np.random.default_rng(0).standard_normal((4096, 3)).astype(np.float32)
    for _ in range(5):
        nns = o3c.nns.NearestNeighborSearch(o3c.Tensor(x))
        nns.knn_index()
        nns.knn_search(o3c.Tensor(x), 16)
    print(json.dumps({"new_threads": len(os.listdir("/proc/self/task")) - before}))
"""


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="a pool larger than the budget needs at least 2 CPUs")
def test_open3d_pool_still_ignores_omp_num_threads():
    """fedrsu.common.tuning.o3d imports open3d with the CPU mask narrowed to ``OMP_NUM_THREADS``
    because open3d's TBB pool takes one thread per CPU of the mask and ignores that variable.
    The probe counts the threads a kNN search starts with a budget of one thread: plain open3d
    (the reason) against fedrsu's import (the guard's case, here as the control). A 2-CPU
    machine shows it (1 extra thread vs 0); a 16-core node would show 15."""
    plain = probe(POOL, "plain", env={"OMP_NUM_THREADS": "1"})
    narrowed = probe(POOL, "narrowed", env={"OMP_NUM_THREADS": "1"})
    assert narrowed["new_threads"] == 0, f"the guard itself no longer works: {narrowed}"
    assert plain["new_threads"] >= 1, (f"open3d's thread pool now honours OMP_NUM_THREADS=1 ({plain}): the CPU-mask "
                                       "narrowing in fedrsu.common.tuning.o3d (_import_open3d) can go")


HEAP = """
    import json, resource, sys
    import numpy as np
    if sys.argv[1:] == ["reuse"]:
        from fedrsu.common.tuning.memory import reuse_freed_memory
        assert reuse_freed_memory()
    n = 64 * 2**20 // 8  # 64 MiB: above glibc's largest dynamic mmap threshold (32 MiB)
    a = np.ones(n); a.sum(); del a  # the first allocation faults its pages in either way
    start = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(20):
        a = np.ones(n); a.sum(); del a
    print(json.dumps({"faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt - start}))
"""


def test_glibc_still_unmaps_large_freed_blocks():
    """fedrsu.common.tuning.memory keeps freed memory in the heap because glibc hands every block
    above its mmap threshold back to the OS on free, so the next one faults its pages in again.
    20 cycles of a 64 MiB buffer: minor page faults with glibc's default policy and with
    ``reuse_freed_memory()`` (measured on a 2-core machine: ~10,900 vs 0-1)."""
    default = probe(HEAP, "default")
    reuse = probe(HEAP, "reuse")
    # at least one fault per 2 MiB (a transparent huge page) of each cycle: 20 * 32
    assert default["faults"] >= 20 * 32 and default["faults"] >= 10 * (reuse["faults"] + 1), (
        f"glibc no longer returns large freed blocks to the OS (minor faults over 20 x 64 MiB: default "
        f"{default['faults']}, reuse_freed_memory {reuse['faults']}): fedrsu.common.tuning.memory can go")
