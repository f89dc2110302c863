"""Process-level tuning for the machines fedrsu trains on: workarounds, not domain code.

Each module works around a cost of a library or of glibc that a training process (one Ray
actor per RSU client, so every cost is paid 21 times per run) would otherwise pay. None of
them changes a result. Each has a guard test (the trick still works) and a *reason* test in
``tests/test_tuning_reasons.py`` that fails, naming the module that can go, once the cost it
works around has disappeared (e.g. after a torch, open3d or glibc upgrade).

``optim`` -- Adam and SGD with ``torch.optim``'s CPU update rules, without ``torch.optim``.
    Why: ``torch.optim`` imports ``torch._dynamo`` (the compiler stack; with torch 2.13 already
    when an ``Adam`` is built): about 1-1.5 s CPU and ~60 MiB private memory per training
    process (``bench/runtime.py``, ``docs/ARCHITECTURE.md``, "What a client actor process loads").
    Guard: ``tests/test_optim.py`` (same trajectories as ``torch.optim``; a local round leaves
    ``torch._dynamo`` unimported).
    Can go when ``test_torch_optim_still_imports_the_compiler_stack`` fails.

``o3d`` (viewer) -- open3d imported with its Plotly/Dash viewer deferred to first use.
    Why: ``import open3d`` imports Dash, Plotly, Flask and IPython: ~0.35 s and ~25 MiB
    private memory per process (``/proc/<pid>/smaps_rollup``), for a viewer no actor uses.
    Guard: ``tests/test_actor_imports.py`` (a client process loads no web viewer; the viewer
    still works when called; the models and losses import without open3d at all, which
    :func:`fedrsu.common.tuning.o3d.load_open3d` imports on the first CPU neighbour search too large
    for the dense one, :func:`fedrsu.sceneflow.ops.dense_searches_cpu`).
    Can go when ``test_plain_open3d_import_still_loads_the_web_viewer`` fails.

``o3d`` (thread pool) -- open3d imported with the CPU mask narrowed to ``OMP_NUM_THREADS``.
    Why: open3d's TBB pool ignores ``OMP_NUM_THREADS`` and takes a thread per CPU of the mask
    at load: a one-CPU actor on a 16-core node gets 15 extra threads competing with its
    neighbours; on an idle 2-core machine a 2048-point kNN loop used 1.8x its wall time in CPU
    (``docs/ARCHITECTURE.md``, "open3d's thread pool follows the actor's CPUs").
    Guard: ``tests/test_memory.py::test_open3d_neighbour_search_honours_omp_num_threads``.
    Can go when ``test_open3d_pool_still_ignores_omp_num_threads`` fails.

``memory`` -- glibc keeps freed memory in the heap while training; trimmed between calls.
    Why: glibc serves allocations above its mmap threshold (at most 32 MiB) by a fresh
    ``mmap`` and unmaps them on free, so every large neighbourhood tensor faults its pages in
    again: a 33 MiB ``square().sum(0)`` 10.2 -> 4.1 ms, a FlowStep3D ``paper`` step at 4096
    points 2.6 -> 2.4 s, client actors' minor page faults per 17-client round 66,000 -> 2,500
    and CPU per round 1.83 -> 1.52 s (``bench/backbones.py``, ``docs/ARCHITECTURE.md``, "The
    heap is kept while training and trimmed between calls").
    Guard: ``tests/test_memory.py::test_freed_training_memory_stays_in_the_heap_until_released``.
    Can go when ``test_glibc_still_unmaps_large_freed_blocks`` fails.

Not here, because they are model code: the fused autograd kernels of
:mod:`fedrsu.sceneflow.backbones.layers` (switch: ``fused`` / ``FEDRSU_FUSED=0``; tested against the
textbook path in ``tests/test_layers.py``).

Importing this package imports nothing; import the module you need.
"""
