"""Report figures from MLflow histories: convergence curves per method and per-client bars.

Curves are the per-round values logged by each trial (one value per round; a round re-logged
after a resume counts once), averaged over seeds, with the min-max band only where a method has
several seeds, and the zero-flow reference as a dashed horizontal line on the epe3d panels. The
x axis is the MLflow step: the round index, from 0 (docs/ARCHITECTURE.md, "Units and rounds").
Bars are each client's final epe3d under each method (personalised models where the method has them).
"""
from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator
from mlflow.tracking import MlflowClient

from fedrsu.common import tracking_schema as S

from dashboards.paper_tables import SCALE, Labeller, group_runs
from dashboards.runs import Sweep
from dashboards.store import metric_history

CURVES = ((S.TRAIN_LOSS, "training loss", 1.0), (S.SEEN_EPE3D, "seen clients epe3d (cm)", SCALE),
          (S.UNSEEN_EPE3D, "unseen clients epe3d (cm)", SCALE), (S.pfl_mean("epe3d"), "per-client mean epe3d (cm)", SCALE))


def _figure(width: float, height: float, ncols: int = 1):
    fig = Figure(figsize=(width, height))
    FigureCanvasAgg(fig)
    return fig, fig.subplots(1, ncols, squeeze=False)[0]


def _colors(n: int) -> list:
    from matplotlib import colormaps

    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(n)]


ROUND_AXIS = "round (MLflow step, from 0)"
ZERO_FLOW_LABEL = "zero flow (f = 0, reference)"


def figure_legend(fig, axes, ncol: int | None = None, fontsize: int = 9) -> int:
    """One legend for the whole figure below its panels (each label once, in drawing order); returns its rows."""
    handles: dict[str, object] = {}
    for ax in axes:
        for h, label in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(label, h)
    if not handles:
        return 0
    ncol = ncol or min(3, len(handles))
    fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=ncol, fontsize=fontsize, frameon=False,
               markerscale=2)
    return -(-len(handles) // ncol)


def legend_below(fig, rows: int) -> None:
    """Grow ``fig`` by the height of a :func:`figure_legend` of ``rows`` rows and lay the panels out above it."""
    width, height = fig.get_size_inches()
    legend = 0.25 + 0.22 * rows
    fig.set_size_inches(width, height + legend)
    fig.tight_layout(rect=(0, legend / (height + legend), 1, 1))


def convergence_figure(tracking_uri: str, sweep: Sweep, path: Path, reference: dict[str, float] | None = None) -> Path | None:
    """Write :func:`convergence_plot` to ``path``; None when there is nothing to plot."""
    fig = convergence_plot(tracking_uri, sweep, reference)
    if fig is None:
        return None
    fig.savefig(path, dpi=100)
    return path


def convergence_plot(tracking_uri: str, sweep: Sweep, reference: dict[str, float] | None = None) -> Figure | None:
    """One panel per curve in :data:`CURVES` that any run logged; one line per method (mean over its seeds, a
    min-max band only where it has several seeds); ``reference`` (``seen/epe3d`` ..., the zero-flow answer)
    draws a horizontal line on the panels of its keys."""
    client = MlflowClient(tracking_uri)
    groups = group_runs(sweep.runs, Labeller(sweep.runs))
    panels = [(k, t, s) for k, t, s in CURVES if any(k in r.metrics for r in sweep.runs)]
    if not panels or not groups:
        return None
    fig, axes = _figure(5.2 * len(panels), 4.6, len(panels))
    colors = _colors(len(groups))
    banded = False
    for ax, (key, title, scale) in zip(axes, panels):
        for color, (label, runs) in zip(colors, groups.items()):
            series = defaultdict(list)
            for r in runs:
                for step, v in metric_history(client, r.run_id, key):
                    series[step].append(scale * v)
            if not series:
                continue
            steps = sorted(series)
            ax.plot(steps, [np.mean(series[s]) for s in steps], marker="o", ms=4, lw=1.6, color=color, label=label)
            if len({r.seed for r in runs}) > 1 and any(len(series[s]) > 1 for s in steps):
                ax.fill_between(steps, [min(series[s]) for s in steps], [max(series[s]) for s in steps], color=color,
                                alpha=0.15)
                banded = True
        if reference and key in reference:
            ax.axhline(scale * reference[key], color="black", ls="--", lw=1.4, label=ZERO_FLOW_LABEL)
        ax.set_title(title)
        ax.set_xlabel(ROUND_AXIS)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
    band = "band: min-max over seeds" if banded else "one seed per method: no band"
    fig.suptitle(f"{sweep.title}: convergence (mean over seeds; {band})")
    legend_below(fig, figure_legend(fig, axes))
    return fig


def per_client_figure(sweep: Sweep, path: Path, metric: str = "epe3d") -> Path | None:
    """Grouped bars: each client's final ``metric`` (cm for epe3d) under each method, mean over seeds."""
    groups = group_runs([r for r in sweep.runs if r.clients()], Labeller(sweep.runs))
    clients = sorted({c for runs in groups.values() for r in runs for c in r.clients()})
    if not clients:
        return None
    scale = SCALE
    fig, (ax,) = _figure(min(18.0, 4.0 + 0.35 * len(clients) * len(groups) ** 0.5 + 0.3 * len(clients)), 4.5)
    width = 0.8 / len(groups)
    x = np.arange(len(clients))
    for i, (color, (label, runs)) in enumerate(zip(_colors(len(groups)), groups.items())):
        values = [np.mean([scale * r.clients()[c][metric] for r in runs if metric in r.clients().get(c, {})] or [np.nan])
                  for c in clients]
        ax.bar(x - 0.4 + (i + 0.5) * width, values, width, color=color, label=label)
    ax.set_xticks(x)
    ax.set_xticklabels(clients, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel(f"final {metric}" + (" (cm)" if metric == "epe3d" else " (%)"))
    ax.set_title(f"{sweep.title}: per-client final {metric}")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    return path


def setting_labels(runs: list) -> dict[str, str]:
    """Run id -> the config settings (params) that differ among ``runs``, seeds left out (they are averaged):
    a label that tells a synchronous run from an asynchronous one, K from K, policy from policy."""
    keys = sorted({k for r in runs for k in r.params})
    varying = [k for k in keys if k != "seed" and len({r.params.get(k) for r in runs}) > 1]
    short = lambda k: k.rsplit(".", 1)[-1] if not k.startswith("fl.stragglers.profiles.") else ".".join(k.split(".")[-2:])  # noqa: E731
    return {r.run_id: "; ".join(f"{short(k)}={r.params.get(k, '-')}" for k in varying) or r.algorithm for r in runs}


def time_to_accuracy_figure(tracking_uri: str, sweep: Sweep, path: Path) -> Path | None:
    """Seen epe3d against the simulated clock (``time/sim_clock_s`` at each evaluated round or server step), one
    line per setting (mean over seeds): synchronous rounds and asynchronous server steps on one time axis. None
    when no run's clock moved (no latency profiles in use)."""
    client = MlflowClient(tracking_uri)
    labels = setting_labels(sweep.runs)
    lines: dict[str, dict[int, list[tuple[float, float]]]] = defaultdict(lambda: defaultdict(list))
    for r in sweep.runs:
        clock = dict(metric_history(client, r.run_id, S.TIME_SIM_CLOCK_S))
        if not clock or max(clock.values()) <= 0:
            continue
        for step, v in metric_history(client, r.run_id, S.SEEN_EPE3D):
            if step in clock:
                lines[labels[r.run_id]][step].append((clock[step], SCALE * v))
    if not lines:
        return None
    fig, (ax,) = _figure(7.5, 4.6)
    for color, (label, steps) in zip(_colors(len(lines)), sorted(lines.items())):
        pts = [(np.mean([t for t, _ in steps[s]]), np.mean([v for _, v in steps[s]])) for s in sorted(steps)]
        ax.plot([t for t, _ in pts], [v for _, v in pts], marker="o", ms=3, color=color, label=label)
    ax.set_xlabel("simulated time (s)")
    ax.set_ylabel("seen clients epe3d (cm)")
    ax.set_title(f"{sweep.title}: time to accuracy (mean over seeds)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    return path
