"""Dataset statistics like the paper's data-property figure and its appendix class-count figure.

The data-property figure is ``fig:data`` in the paper source (Sec. IV-B; Fig. 6 by source order,
"Fig. 5" in issue 3): six panels, sample-level histograms and client-level bars.


Per sample (paper Sec. IV-B): the number of points (training splits), the mean ground-truth
flow magnitude and the share of dynamic points (evaluation splits). Per client: the averages
of those, plus the objects per sample of each class (car, cyclist, pedestrian) where the shard
records them (synthetic shards do). Works on any shard root, synthetic or converted.
"""
from __future__ import annotations

import csv
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from fedrsu.catalog import CLIENTS
from fedrsu.data.shards import SPLITS, read_shard, shard_path

DYNAMIC_THRESHOLD = 0.05  # m per frame (0.5 m/s at 10 Hz): a point moving more counts as dynamic
OBJECT_CLASSES = ("car", "cyclist", "pedestrian")


@dataclass
class SampleStat:
    client: str
    index: int  # Table 1 client index
    split: str
    pair_id: str
    points: int  # stored points of pc1
    raw_points: int | None = None  # sensor returns before the storage bound (synthetic shards record it)
    mean_flow: float | None = None
    dynamic_share: float | None = None
    cars: int | None = None
    cyclists: int | None = None
    pedestrians: int | None = None


@dataclass
class ClientStat:
    index: int
    client: str
    train_pairs: int
    eval_pairs: int
    points: float  # mean points per training sample (sensor returns where recorded, else stored points)
    mean_flow: float | None
    dynamic_share: float | None
    cars: float | None  # mean objects per evaluation sample
    cyclists: float | None
    pedestrians: float | None


def sample_stats(root: str | Path) -> list[SampleStat]:
    """One row per pair of every shard under ``root``, in catalogue order."""
    rows: list[SampleStat] = []
    for info in CLIENTS:
        for split in SPLITS:
            path = shard_path(root, info.client_id, split)
            if not path.exists():
                continue
            shard = read_shard(path)
            objects = shard.meta.get("objects")
            raw = shard.meta.get("raw_points")
            for i, pair in enumerate(shard.pairs):
                row = SampleStat(info.client_id, info.index, split, pair.pair_id, len(pair.pc1))
                if raw is not None and i < len(raw):
                    row.raw_points = int(raw[i])
                if pair.flow is not None:
                    mag = np.linalg.norm(pair.flow, axis=1)
                    row.mean_flow, row.dynamic_share = float(mag.mean()), float((mag > DYNAMIC_THRESHOLD).mean())
                if objects is not None and i < len(objects):
                    row.cars, row.cyclists, row.pedestrians = (int(v) for v in objects[i])
                rows.append(row)
    return rows


def _points(row: SampleStat) -> int:
    return row.raw_points if row.raw_points is not None else row.points


def _mean(values: list[float | int | None]) -> float | None:
    v = [x for x in values if x is not None]
    return float(np.mean(v)) if v else None


def client_stats(samples: list[SampleStat]) -> list[ClientStat]:
    out = []
    for info in CLIENTS:
        rows = [r for r in samples if r.client == info.client_id]
        if not rows:
            continue
        train = [r for r in rows if r.split == "train"]
        evals = [r for r in rows if r.split != "train"]
        out.append(ClientStat(info.index, info.client_id, len(train), len(evals),
                              _mean([_points(r) for r in train]) or _mean([_points(r) for r in rows]) or 0.0,
                              _mean([r.mean_flow for r in evals]), _mean([r.dynamic_share for r in evals]),
                              _mean([r.cars for r in evals]), _mean([r.cyclists for r in evals]),
                              _mean([r.pedestrians for r in evals])))
    return out


def _write_csv(path: Path, rows: list) -> None:
    if not rows:
        path.write_text("")
        return
    names = [f.name for f in fields(rows[0])]
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=names)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if v is None else v) for k, v in asdict(r).items()})


def _fmt(v: float | None, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def client_table(stats: list[ClientStat]) -> str:
    """A Markdown table, one row per client."""
    head = "| # | client | train | eval | points | mean flow (m) | dynamic | cars | cyclists | pedestrians |"
    lines = [head, "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for s in stats:
        lines.append(f"| {s.index} | {s.client} | {s.train_pairs} | {s.eval_pairs} | {s.points:.0f} | "
                     f"{_fmt(s.mean_flow, '.3f')} | {_fmt(s.dynamic_share, '.1%')} | {_fmt(s.cars, '.1f')} | "
                     f"{_fmt(s.cyclists, '.1f')} | {_fmt(s.pedestrians, '.1f')} |")
    return "\n".join(lines)


def plot_data_properties(samples: list[SampleStat], stats: list[ClientStat], path: Path) -> None:
    """Sample-level histograms (top) and client-level bars (bottom), as in the paper's ``fig:data``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(15, 8))
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 3)
    train = [_points(r) for r in samples if r.split == "train"] or [_points(r) for r in samples]
    flow = [r.mean_flow for r in samples if r.mean_flow is not None]
    dyn = [r.dynamic_share for r in samples if r.dynamic_share is not None]
    for ax, values, title, xlabel in ((axes[0, 0], train, "(a) Point-Sample", "points per sample"),
                                      (axes[0, 1], flow, "(b) Flow-Sample", "mean flow (m)"),
                                      (axes[0, 2], dyn, "(c) Dynamic-Sample", "dynamic point share")):
        if values:
            ax.hist(values, bins=30, color="tab:blue")
        else:
            ax.text(0.5, 0.5, "no data", ha="center", transform=ax.transAxes)
        ax.set_title(title)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("samples")
    idx = [s.index for s in stats]
    for ax, values, title in ((axes[1, 0], [s.points for s in stats], "(d) Point-Client"),
                              (axes[1, 1], [s.mean_flow for s in stats], "(e) Flow-Client"),
                              (axes[1, 2], [s.dynamic_share for s in stats], "(f) Dynamic-Client")):
        ax.bar(idx, [0 if v is None else v for v in values], color="tab:orange")
        ax.set_title(title)
        ax.set_xlabel("client index (Table 1)")
        ax.set_xticks(idx)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def plot_class_counts(stats: list[ClientStat], path: Path) -> None:
    """Objects per evaluation sample and class, per client (the paper's appendix figure)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rows = [s for s in stats if s.cars is not None]
    fig = Figure(figsize=(10, 4))
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    bottom = np.zeros(len(rows))
    for name in ("cars", "cyclists", "pedestrians"):
        values = np.array([getattr(s, name) for s in rows])
        ax.bar([s.index for s in rows], values, bottom=bottom, label=name)
        bottom += values
    ax.set_xlabel("client index (Table 1)")
    ax.set_ylabel("objects per sample")
    ax.set_xticks([s.index for s in rows])
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def write_statistics(root: str | Path, out: str | Path) -> dict[str, Path]:
    """samples.csv, clients.csv, clients.md, data_properties.png and class_counts.png under ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    samples = sample_stats(root)
    if not samples:
        raise FileNotFoundError(f"no shards found under '{root}'")
    stats = client_stats(samples)
    paths = {"samples": out / "samples.csv", "clients": out / "clients.csv", "table": out / "clients.md",
             "data_properties": out / "data_properties.png", "class_counts": out / "class_counts.png"}
    _write_csv(paths["samples"], samples)
    _write_csv(paths["clients"], stats)
    paths["table"].write_text(client_table(stats) + "\n")
    plot_data_properties(samples, stats, paths["data_properties"])
    if any(s.cars is not None for s in stats):
        plot_class_counts(stats, paths["class_counts"])
    else:
        del paths["class_counts"]
    return paths
