"""Comparison tables from MLflow runs (one row per trial of a sweep)."""
from __future__ import annotations

from mlflow.tracking import MlflowClient

from fedrsu import tracking_schema as S

from dashboards import store

COLUMNS = tuple((S.eval_metric(scope, m), f"{scope} {m}") for scope in S.EVAL_SCOPES for m in ("epe3d", "accs", "accr"))


def child_runs(tracking_uri: str, parent_run_id: str):
    client = MlflowClient(tracking_uri)
    parent = client.get_run(parent_run_id)
    return store.child_runs(client, parent.info.experiment_id, parent_run_id)


def format_table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    line = lambda cells: "  ".join(c.ljust(w) if i < 3 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))  # noqa: E731
    return "\n".join([line(header), line(["-" * w for w in widths]), *map(line, rows)])


def comparison_table(tracking_uri: str, parent_run_id: str) -> str:
    """Final seen/unseen epe3d (m), accs and accr (%) per trial, best seen epe3d first. A failed trial
    shows no results (what it logged is not the trial's result), its status with a note number, and
    the note after the table gives its reason (``fedrsu.error``)."""
    rows, notes = [], []
    for run in child_runs(tracking_uri, parent_run_id):
        t, m = run.data.tags, run.data.metrics
        error = store.run_error(run)
        cells = [t.get(S.TAG_ALGORITHM, "?"), t.get(S.TAG_BACKBONE, "?"), t.get(S.TAG_PARTICIPATION, "?")]
        for key, _ in COLUMNS:
            v = None if error is not None else m.get(key)
            cells.append("-" if v is None else (f"{v:.4f}" if key.endswith("epe3d") else f"{100 * v:.2f}"))
        if error is not None:
            notes.append((t.get(S.TAG_TRIAL) or run.info.run_name or run.info.run_id, error))
            cells.append(f"{run.info.status} [{len(notes)}]")
        else:
            cells.append(run.info.status)
        rows.append((error is not None, m.get(S.SEEN_EPE3D, float("inf")), cells))
    rows.sort(key=lambda r: r[:2])
    header = ["algorithm", "backbone", "participation", *(label for _, label in COLUMNS), "status"]
    table = format_table(header, [c for *_, c in rows])
    return "\n".join([table, *(f"[{i}] {name}: {why}" for i, (name, why) in enumerate(notes, 1))])
