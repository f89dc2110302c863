"""Report figures of a search (a grid's ``search:`` section): per grid point, the search metric against each tuned
value (one point per trial, the trials a scheduler stopped hollow), and the trials' learning curves coloured by
how many rounds each ran."""
from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

from mlflow.tracking import MlflowClient

from fedrsu.common import tracking_schema as S

from dashboards.figures import _colors, _figure
from dashboards.runs import Sweep, TrialRecord
from dashboards.store import metric_history


def search_runs(sweep: Sweep) -> dict[str, list[TrialRecord]]:
    """The sweep's search trials by grid point (empty: not a search)."""
    out: dict[str, list[TrialRecord]] = defaultdict(list)
    for r in sweep.runs:
        if r.tags.get(S.TAG_PHASE) == S.PHASE_SEARCH:
            out[r.tags.get(S.TAG_POINT, "?")].append(r)
    return dict(out)


def table_runs(sweep: Sweep) -> Sweep:
    """The runs the report's tables read: a search's reruns of its best configurations when it has them, else the
    runs that are not search trials, else all."""
    then = [r for r in sweep.runs if r.tags.get(S.TAG_PHASE) == S.PHASE_THEN]
    plain = [r for r in sweep.runs if S.TAG_PHASE not in r.tags]
    runs = then or plain or sweep.runs
    return Sweep(sweep.experiment, sweep.title, runs, sweep.sweep_ids, sweep.tags, sweep.skipped)


def _metric(sweep: Sweep) -> str:
    metrics = {k for r in sweep.runs for k in r.metrics if k.startswith(S.VAL + "/")}
    return S.val_metric("epe3d") if S.val_metric("epe3d") in metrics else S.val_metric("loss")


def value_figure(sweep: Sweep, path: Path) -> Path | None:
    """Per grid point and tuned key: the final search metric of every trial against the value it sampled."""
    points = search_runs(sweep)
    if not points:
        return None
    metric = _metric(sweep)
    panels = [(p, k) for p, runs in sorted(points.items())
              for k in sorted({k for r in runs for k in json.loads(r.tags.get(S.TAG_SAMPLED, "{}"))})]
    if not panels:
        return None
    fig, axes = _figure(4.2 * len(panels), 3.8, len(panels))
    for ax, (point, key) in zip(axes, panels):
        for r in points[point]:
            value = json.loads(r.tags.get(S.TAG_SAMPLED, "{}")).get(key)
            if value is None or metric not in r.metrics:
                continue
            stopped = S.TAG_STOPPED_EARLY in r.tags
            ax.scatter([value], [r.metrics[metric]], s=30, facecolors="none" if stopped else "C0", edgecolors="C0")
        if key.endswith(("lr", "mu", "lambda")):
            ax.set_xscale("log")
        ax.set_xlabel(key)
        ax.set_ylabel(metric)
        ax.set_title(point, fontsize=9)
        ax.grid(alpha=0.3)
    fig.suptitle(f"{sweep.title}: {metric} against each searched value (hollow: stopped early)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    return path


def curves_figure(tracking_uri: str, sweep: Sweep, path: Path) -> Path | None:
    """Per grid point: every trial's search metric over its rounds, coloured by how many rounds it ran."""
    points = search_runs(sweep)
    if not points:
        return None
    client, metric = MlflowClient(tracking_uri), _metric(sweep)
    fig, axes = _figure(5.0 * len(points), 3.8, len(points))
    for ax, (point, runs) in zip(axes, sorted(points.items())):
        histories = {r.run_id: metric_history(client, r.run_id, metric) for r in runs}
        lengths = sorted({len(h) for h in histories.values() if h})
        colors = dict(zip(lengths, _colors(len(lengths))))
        for h in histories.values():
            if h:
                ax.plot([s + 1 for s, _ in h], [v for _, v in h], color=colors[len(h)], marker="o", ms=2)
        for n in lengths:
            ax.plot([], [], color=colors[n], label=f"ran {n} round{'s' if n > 1 else ''}")
        ax.set_xlabel("round")
        ax.set_ylabel(metric)
        ax.set_title(point, fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"{sweep.title}: the search's trials ({metric} per round)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    return path
