"""Dataset statistics of a sweep's clients (the paper's data-property figure, fig:data), from the shards its trials read.

The clients are every client any of the sweep's runs used (training, vehicle and unseen
clients); synthetic shards are regenerated deterministically if this machine does not cache them.
The table marks the unseen (held-out) clients, whose training split no run trains on, and the clients
without a test split (no ground truth: LUMPI, vehicles), which therefore have no metric anywhere in the report.
"""
from __future__ import annotations

from pathlib import Path

from fedrsu.catalog import ALL_CLIENT_IDS, VEHICLE_CLIENTS, client_info
from fedrsu.common import tracking_schema as S
from fedrsu.config import ExperimentConfig
from fedrsu.data.training.sources import ensure_synthetic_dataset, synthetic_root
from fedrsu.data.training.statistics import ClientStat, client_stats, plot_data_properties, sample_stats

from dashboards.runs import TrialRecord
from dashboards.table_model import Cell, Table

STAT_COLUMNS = (("train pairs", "train_pairs", 1, 0), ("eval pairs", "eval_pairs", 1, 0), ("points / sample", "points", 1, 0),
                ("mean flow (m)", "mean_flow", 1, 3), ("dynamic points (%)", "dynamic_share", 100, 1))


def sweep_clients(runs: list[TrialRecord]) -> list[str]:
    """Every client of any run (training, its V vehicle clients, unseen), in catalogue order."""
    used = set()
    for r in runs:
        used.update(r.param_list(S.PARAM_CLIENTS) + r.param_list(S.PARAM_UNSEEN_CLIENTS) + list(VEHICLE_CLIENTS[: r.V]))
    return [c for c in ALL_CLIENT_IDS if c in used]


def unseen_clients(runs: list[TrialRecord]) -> set[str]:
    """The clients held out from training in the runs (unseen in one run, trained on in none)."""
    trained = {c for r in runs for c in r.param_list(S.PARAM_CLIENTS) + list(VEHICLE_CLIENTS[: r.V])}
    return {c for r in runs for c in r.param_list(S.PARAM_UNSEEN_CLIENTS)} - trained


def no_test_clients(clients: list[str]) -> list[str]:
    """The clients without a test split (no ground-truth flow: no metric is ever computed for them)."""
    return [c for c in clients if not client_info(c).has_gt]


UNSEEN_MARK, NO_TEST_MARK = "[unseen]", "[no test split]"


def stats_table(stats: list[ClientStat], title: str, unseen: set[str] = frozenset()) -> Table:
    table = Table("dataset", "Dataset statistics", f"{title}: per client, the training and evaluation pairs, the mean "
                  "points of a training sample, and on the evaluation pairs the mean ground-truth flow and the share of "
                  "points moving more than 0.05 m (the paper's data-property figure).", [(name,) for name, *_ in STAT_COLUMNS],
                  row_header="Client (Table 1 index)")
    for s in stats:
        cells = []
        for _, attr, scale, digits in STAT_COLUMNS:
            v = getattr(s, attr)
            if attr == "train_pairs" and s.client in unseen:
                v = None  # its shard has a training split, but no run trains on it
            cells.append(None if v is None else Cell((scale * float(v),), digits=digits))
        marks = [UNSEEN_MARK] * (s.client in unseen) + [NO_TEST_MARK] * (s.client in no_test_clients([s.client]) or not s.eval_pairs)
        table.rows.append((" ".join([f"{s.index} {s.client}", *marks]), cells))
    held = [s.client for s in stats if s.client in unseen]
    if held:
        table.notes.append(f"{UNSEEN_MARK} held out from training (evaluated only, 'On Unseen Clients'): {', '.join(held)}; "
                           "no run trains on their shards' training split, so their train pairs read '-'.")
    untested = [s.client for s in stats if s.client in no_test_clients([s.client]) or not s.eval_pairs]
    if untested:
        table.notes.append(f"{NO_TEST_MARK} no test split (no ground-truth flow), therefore no metric in any table or "
                           f"plot: {', '.join(untested)}.")
    return table


def data_statistics(cfg: ExperimentConfig, clients: list[str], figure: Path, title: str,
                    unseen: set[str] = frozenset()) -> tuple[Path, Table]:
    """The data-property figure at ``figure`` and the per-client table of ``clients``, read from the
    shards ``cfg.data`` names (a run of the sweep: same source, size and data seed)."""
    if cfg.data.source == "synthetic":
        ensure_synthetic_dataset(cfg.data, clients)
        root = synthetic_root(cfg.data)
    else:
        root = Path(cfg.data.shard_dir).expanduser()
    samples = [s for s in sample_stats(root) if s.client in clients]
    if not samples:
        raise FileNotFoundError(f"no shards of {clients} under {root}")
    stats = client_stats(samples)
    figure.parent.mkdir(parents=True, exist_ok=True)
    plot_data_properties(samples, stats, figure)
    return figure, stats_table(stats, title, unseen)
