"""Comparison tables from MLflow runs (one row per trial of a sweep)."""
from __future__ import annotations

from mlflow.tracking import MlflowClient

from fedrsu.common import tracking_schema as S

from dashboards import store

# the paper's columns per scope, then epe3d on moving points (where zero flow is wrong by the whole motion)
# (epe3d in metres as MLflow logs it, accs / accr in %; the header says which)
COLUMNS = tuple((S.eval_metric(scope, m), f"{scope} {m.replace('epe3d_dyn', 'epe3d moving')} ({'m' if 'epe3d' in m else '%'})")
                for scope in S.EVAL_SCOPES for m in ("epe3d", "accs", "accr", "epe3d_dyn"))
LABELS = {label for _, label in COLUMNS}


# setting columns shown only when they differ among a sweep's trials (a grid axis beyond the three always shown)
VARYING = (("M", lambda run: run.data.tags.get(S.TAG_M, "?")), ("V", lambda run: run.data.tags.get(S.TAG_V, "?")),
           ("seed", lambda run: run.data.tags.get(S.TAG_SEED, "?")), ("upload", lambda run: S.compression_label(run.data.params)))


def _cell(key: str, v: float | None) -> str:
    return "-" if v is None else (f"{v:.4f}" if "epe3d" in key else f"{100 * v:.2f}")


def zero_flow_row(runs, settings: int = 3) -> list[str] | None:
    """The reference row: zero flow on the trials' test points, when every trial that logged it agrees
    (trials of one sweep score the same points; a grid over the data has no single reference)."""
    rows = {tuple(round(r.data.metrics[S.ZERO_FLOW + "/" + key], 9) if S.ZERO_FLOW + "/" + key in r.data.metrics else None
                  for key, _ in COLUMNS) for r in runs if any(k.startswith(S.ZERO_FLOW + "/") for k in r.data.metrics)}
    if len(rows) != 1:
        return None
    (values,) = rows
    return ["zero flow", *(["-"] * (settings - 1)), *(_cell(key, v) for (key, _), v in zip(COLUMNS, values)), "reference"]


def child_runs(tracking_uri: str, parent_run_id: str):
    client = MlflowClient(tracking_uri)
    parent = client.get_run(parent_run_id)
    return store.child_runs(client, parent.info.experiment_id, parent_run_id)


def format_table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    left = next((i for i, h in enumerate(header) if h in LABELS), len(header))  # setting columns left-aligned
    line = lambda cells: "  ".join(c.ljust(w) if i < left else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))  # noqa: E731
    return "\n".join([line(header), line(["-" * w for w in widths]), *map(line, rows)])


def comparison_table(tracking_uri: str, parent_run_id: str) -> str:
    """Final seen/unseen epe3d (m), accs and accr (%) per trial, best seen epe3d first. A failed trial
    shows no results (what it logged is not the trial's result), its status with a note number, and
    the note after the table gives its reason (``fedrsu.error``)."""
    rows, notes = [], []
    runs = child_runs(tracking_uri, parent_run_id)
    varying = [(name, of) for name, of in VARYING if len({of(r) for r in runs}) > 1]
    for run in runs:
        t, m = run.data.tags, run.data.metrics
        error = store.run_error(run)
        cells = [t.get(S.TAG_ALGORITHM, "?"), t.get(S.TAG_BACKBONE, "?"), t.get(S.TAG_PARTICIPATION, "?"),
                 *(of(run) for _, of in varying)]
        for key, _ in COLUMNS:
            cells.append(_cell(key, None if error is not None else m.get(key)))
        if error is not None:
            notes.append((t.get(S.TAG_TRIAL) or run.info.run_name or run.info.run_id, error))
            cells.append(f"{run.info.status} [{len(notes)}]")
        else:
            cells.append(run.info.status)
        rows.append((error is not None, m.get(S.SEEN_EPE3D, float("inf")), cells))
    rows.sort(key=lambda r: r[:2])
    header = ["algorithm", "backbone", "participation", *(name for name, _ in varying),
              *(label for _, label in COLUMNS), "status"]
    reference = zero_flow_row([r for r in runs if store.run_error(r) is None], 3 + len(varying))
    table = format_table(header, [c for *_, c in rows] + ([reference] if reference else []))
    return "\n".join([table, *(f"[{i}] {name}: {why}" for i, (name, why) in enumerate(notes, 1))])
