"""open3d, imported without its Plotly/Dash web viewer.

``import open3d`` always runs ``open3d.visualization.draw_plotly``, which imports Dash, Plotly,
Flask and IPython: about 0.35 s and 27 MiB of private memory per process (measured with
``/proc/<pid>/smaps_rollup``), paid by every RSU client actor although fedrsu only uses open3d's
tensor core (neighbour search) and ray casting. This module registers that viewer module as a
proxy before open3d is imported; its three functions load the real module on first call, so
``open3d.visualization.draw_plotly(...)`` still works for anyone who wants it.

It also makes open3d's thread pool honour ``OMP_NUM_THREADS`` (see :func:`_import_open3d`).

Nothing is imported until it is asked for: :func:`load_open3d` imports open3d on its first call
and returns the module (the math in :mod:`fedrsu.sceneflow.ops` calls it inside the CPU neighbour searches,
so importing the models and losses loads no open3d); ``from fedrsu.common.tuning.o3d import open3d``
imports it at once. If open3d was already imported elsewhere, this changes nothing.
"""
from __future__ import annotations

import functools
import importlib
import importlib.machinery
import importlib.util
import os
import sys
import types

VIEWER = "open3d.visualization.draw_plotly"
VIEWER_FUNCTIONS = ("get_plotly_fig", "draw_plotly", "draw_plotly_server")


def _load_viewer() -> types.ModuleType:
    """Replace the proxy by the real viewer module (importing Dash and Plotly now)."""
    current = sys.modules.get(VIEWER)
    if current is not None and not getattr(current, "__fedrsu_proxy__", False):
        return current
    package = sys.modules["open3d.visualization"]
    spec = importlib.machinery.PathFinder.find_spec(VIEWER, package.__path__)
    module = importlib.util.module_from_spec(spec)
    sys.modules[VIEWER] = module
    spec.loader.exec_module(module)
    for name in VIEWER_FUNCTIONS:  # the package re-exports them: point those at the real ones
        setattr(package, name, getattr(module, name))
    return module


def _forwarder(name: str):
    def call(*args, **kwargs):
        return getattr(_load_viewer(), name)(*args, **kwargs)

    call.__name__ = name
    call.__doc__ = f"open3d.visualization.{name}, loaded on first use (see fedrsu.common.tuning.o3d)."
    return call


def _other_attribute(attr: str):
    """Any other public name: from the real module. Dunders (``__path__``, asked by the import
    system itself) are not forwarded, or importing open3d would load the viewer at once."""
    if attr.startswith("__"):
        raise AttributeError(attr)
    return getattr(_load_viewer(), attr)


def _install_proxy() -> None:
    if "open3d" in sys.modules or VIEWER in sys.modules:
        return
    proxy = types.ModuleType(VIEWER, "Proxy of open3d's Plotly viewer; loads it on first use (fedrsu.common.tuning.o3d).")
    proxy.__fedrsu_proxy__ = True
    for name in VIEWER_FUNCTIONS:
        setattr(proxy, name, _forwarder(name))
    proxy.__getattr__ = _other_attribute
    sys.modules[VIEWER] = proxy


def pool_threads() -> int | None:
    """The thread budget a process was given (``OMP_NUM_THREADS``, which Ray sets for every
    actor from its ``num_cpus``), when it is below the CPUs the process may run on."""
    try:
        threads = int(os.environ.get("OMP_NUM_THREADS", ""))
    except ValueError:
        return None
    return threads if 0 < threads < len(os.sched_getaffinity(0)) else None


def _import_open3d() -> types.ModuleType:
    """Import open3d, its TBB pool sized to :func:`pool_threads`.

    open3d's neighbour search runs on a TBB pool that ignores ``OMP_NUM_THREADS`` and takes one
    thread per CPU of the importing thread's affinity mask, read once when the library loads.
    A client actor given one CPU on an N-core node would get N - 1 pool threads competing with
    the actors next to it (on an idle 2-core machine a 2048-point kNN loop used 1.8x its wall
    time in CPU through that pool). So the import runs with the mask narrowed to the budget, and
    restored right after: only the pool's size changes, not where threads run.
    """
    threads, mask = pool_threads(), os.sched_getaffinity(0)
    narrowed = False
    if threads is not None:
        try:
            os.sched_setaffinity(0, sorted(mask)[:threads])
            narrowed = True
        except OSError:  # a sandbox that forbids changing the mask: open3d keeps its default pool
            pass
    try:
        return importlib.import_module("open3d")
    finally:
        if narrowed:
            os.sched_setaffinity(0, mask)


_install_proxy()


@functools.cache
def load_open3d() -> types.ModuleType:
    """The open3d module, imported on the first call (viewer deferred, pool sized to the budget)."""
    _install_proxy()
    return _import_open3d()


def __getattr__(name: str):
    """``fedrsu.common.tuning.o3d.open3d`` (and ``from ... import open3d``): the module, loaded now."""
    if name == "open3d":
        return load_open3d()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["load_open3d", "open3d"]
