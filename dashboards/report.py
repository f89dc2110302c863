"""``python -m dashboards.report``: the paper's tables and figures from a sweep's MLflow runs.

Writes ``report.html`` (static; figures in ``figures/``), ``report.md`` (the same tables in
Markdown) and ``runs.csv`` (every trial with its final metrics) under ``--out``. One section
per experiment: its latest sweep by default (``--sweep all`` pools every sweep of it, or give a
parent run id). Each section holds the paper tables its runs can fill (generalization,
personalization, M, backbones, V), convergence curves, per-client bars, the Fig. 7 flow
picture and the dataset statistics; every method row links to its runs in the MLflow UI (an http
store's own UI, else ``--mlflow-ui-url``, the ``mlflow ui`` address the sweep prints).

Units and rounds (docs/ARCHITECTURE.md): MLflow and ``runs.csv`` keep metres and fractions (the CSV
header names the unit: ``seen/epe3d_m``, ``seen/accs_frac``); the tables and figures show cm and %
as the paper does, and say so in every header; rounds are MLflow steps, numbered from 0.

``--sweep latest`` (and ``all``) pass over sweeps that never started a trial (a sweep that failed at
start-up); the output says which sweep each section shows. Bad input (an ``--out`` that is a file or
cannot be written, a tracking URI that is no MLflow store, a missing experiment or sweep) is one
``error: ...`` line and exit status 2, checked before anything is written; ``--verbose`` adds the
traceback (:mod:`fedrsu.common.cli_errors`).
"""
from __future__ import annotations

import argparse
import csv
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from mlflow.tracking import MlflowClient

from fedrsu.common import tracking_schema as S
from fedrsu.common.cli_errors import check_out_dir, run_cli
from fedrsu.common.tracking_store import check_tracking_store

from dashboards.figures import convergence_figure, per_client_figure, time_to_accuracy_figure
from dashboards.search_figures import curves_figure, table_runs, value_figure
from dashboards.page import FigureRef, Section, html_page, markdown_page
from dashboards.paper_tables import paper_tables
from dashboards.run_links import DEFAULT_UI_URL, link_rows, run_url, ui_base
from dashboards.runs import Sweep, load_sweeps, run_config, store_error_message
from dashboards.table_model import Table

RUN_COLUMNS = (*(S.eval_metric(scope, m) for scope in S.EVAL_SCOPES for m in ("epe3d", "accs", "accr")),
               S.pfl_mean("epe3d"), S.pfl_std("epe3d"), S.TRAIN_LOSS, S.SUMMARY_BEST_SEEN_EPE3D, S.SUMMARY_TRAIN_TIME_S)


def csv_column(key: str) -> str:
    """A ``runs.csv`` header: the MLflow key with its unit (``_m`` for epe3d in metres, ``_frac`` for accs / accr
    as fractions); keys that carry a unit already (``..._s``) or have none (the loss) stay as they are."""
    if "epe3d" in key:
        return f"{key}_m"
    if key.rsplit("/", 1)[-1].startswith(("accs", "accr")):
        return f"{key}_frac"
    return key


@dataclass
class Report:
    out: Path
    html: Path
    markdown: Path
    runs_csv: Path
    tables: dict[str, list[Table]] = field(default_factory=dict)  # section title -> tables
    figures: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", text).strip("_").lower() or "section"


def _meta(sweep: Sweep) -> list[str]:
    statuses: dict[str, int] = {}
    for r in sweep.runs:
        statuses[r.status] = statuses.get(r.status, 0) + 1
    lines = [f"MLflow experiment '{sweep.experiment}', sweep run(s) {', '.join(sweep.sweep_ids)}; grid '{sweep.tags.get(S.TAG_GRID, '?')}', "
             f"preset '{sweep.scale_preset}'; {len(sweep.runs)} trial runs in the tables "
             f"({', '.join(f'{n} {s}' for s, n in sorted(statuses.items())) or 'none'}).",
             f"{sweep.selection[0].upper()}{sweep.selection[1:]}." if sweep.selection else ""]
    lines = [line for line in lines if line]
    if sweep.skipped:
        lines.append(f"{sweep.skipped} unfinished trial run(s) left out (--include-unfinished shows them).")
    return lines


def _reference(tracking_uri: str, sweep: Sweep, notes: list[str]) -> dict[str, float] | None:
    """The zero-flow answer on the test points of the sweep's first run (needs its shards)."""
    from dashboards.evaluation_points import zero_flow_reference

    if not sweep.runs:
        return None
    try:
        return zero_flow_reference(run_config(MlflowClient(tracking_uri), sweep.runs[0]))
    except (OSError, LookupError, ValueError) as exc:
        notes.append(f"Zero-flow reference skipped: {exc}")
        return None


def _client_reference(tracking_uri: str, notes: list[str]):
    """The per-client tables' zero-flow row: a run -> f = 0's mean and std over the clients of its per-client
    metrics, on its own test points (one scoring per data setting and client set; None where it cannot be scored)."""
    from dashboards.evaluation_points import zero_flow_client_summary

    client, scored = MlflowClient(tracking_uri), {}

    def reference(run):
        try:
            cfg = run_config(client, run)
            key = (repr(cfg.data), cfg.eval.max_pairs, tuple(sorted(run.clients())))
            if key not in scored:
                scored[key] = zero_flow_client_summary(cfg, key[2])
            return scored[key]
        except (OSError, LookupError, ValueError) as exc:
            if not any(n.startswith("Per-client zero-flow reference skipped") for n in notes):
                notes.append(f"Per-client zero-flow reference skipped: {exc}")
            return None
    return reference


def _section(tracking_uri: str, sweep: Sweep, fig_dir: Path, flow: bool, data_stats: bool, report: Report,
             ui: str) -> Section:
    from dashboards.data_stats import no_test_clients, sweep_clients, unseen_clients

    slug = _slug(sweep.title)
    notes: list[str] = []
    reference = _reference(tracking_uri, sweep, notes) if data_stats else None
    tabled = table_runs(sweep)
    client_reference = _client_reference(tracking_uri, notes) if data_stats else None
    sec = Section(sweep.title, slug, _meta(sweep), paper_tables(tabled, reference, client_reference), notes=notes)
    records = {r.run_id: r for r in [*sweep.runs, *tabled.runs]}
    for table in sec.tables:
        link_rows(table, records, ui)
    untested = no_test_clients(sweep_clients(sweep.runs))
    no_metric = (f" {', '.join(untested)} {'has' if len(untested) == 1 else 'have'} no test split and therefore no bar."
                 if untested else "")

    def add(path: Path | None, caption: str) -> None:
        if path is not None:
            sec.figures.append(FigureRef(f"{fig_dir.name}/{path.name}", caption))
            report.figures.append(path)

    add(convergence_figure(tracking_uri, sweep, fig_dir / f"{slug}_convergence.png", reference),
        "Convergence per method: training loss and epe3d (cm) after every round, against the MLflow step (the round "
        "index, from 0); mean over seeds, a min-max band only where a method has several seeds"
        + ("; dashed: the zero-flow reference (predicting no motion)." if reference else "."))
    add(time_to_accuracy_figure(tracking_uri, sweep, fig_dir / f"{slug}_time_to_accuracy.png"),
        "Time to accuracy: seen epe3d against the simulated clock (synchronous rounds and asynchronous server "
        "steps on one time axis), one line per setting.")
    add(per_client_figure(tabled, fig_dir / f"{slug}_clients.png"), "Per-client final epe3d (cm) of every method." + no_metric)
    add(value_figure(sweep, fig_dir / f"{slug}_search_values.png"),
        "Search: each trial's validation metric against the values it sampled, per grid point (hollow: a scheduler "
        "stopped it); the tables above read the reruns of each point's best values.")
    add(curves_figure(tracking_uri, sweep, fig_dir / f"{slug}_search_curves.png"),
        "Search: the trials' validation metric per round, coloured by how many rounds each ran.")
    if flow:
        from dashboards.flow_figure import flow_figure

        try:
            made = flow_figure(tracking_uri, sweep, fig_dir / f"{slug}_flow.png")
        except (LookupError, OSError, KeyError) as exc:
            sec.notes.append(f"Flow picture skipped: {exc}")
        else:
            if made is None:
                sec.notes.append("Flow picture skipped: no trial logged its final model (TrialRun.log_final).")
            else:
                path, panels = made
                add(path, "Fig. 7 layout: source points (black rings, drawn first) and predicted "
                    "points, blue where epe3d < 0.3 m, red elsewhere; the first two panels are the references, ground "
                    "truth (source + ground-truth flow) and zero flow (the source itself against the grey target): "
                    + "; ".join(f"{p['method']} {100 * p['epe3d']:.1f} cm, {100 * p['correct']:.0f}% correct"
                                for p in panels))
    if data_stats and sweep.runs:
        from dashboards.data_stats import data_statistics

        try:
            cfg = run_config(MlflowClient(tracking_uri), sweep.runs[0])
            figure, table = data_statistics(cfg, sweep_clients(sweep.runs), fig_dir / f"{slug}_data_properties.png",
                                            sweep.title, unseen_clients(sweep.runs))
        except (OSError, LookupError, ValueError) as exc:
            sec.notes.append(f"Dataset statistics skipped: {exc}")
        else:
            sec.tables.append(table)
            add(figure, "Dataset statistics (layout of the paper's data-property figure, fig:data): points per sample, flow size and dynamic share, per "
                        "sample (top) and per client (bottom).")
    return sec


def write_runs_csv(sweeps: list[Sweep], path: Path, ui: str = DEFAULT_UI_URL) -> None:
    """Every trial with its final metrics as MLflow holds them (metres, fractions; :func:`csv_column`) and its UI link."""
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["experiment", "run_id", "name", "status", "algorithm", "backbone", "participation", "M", "V", "seed",
                    "preset", *map(csv_column, RUN_COLUMNS), "mlflow_url"])
        for s in sweeps:
            for r in s.runs:
                w.writerow([s.experiment, r.run_id, r.name, r.status, r.algorithm, r.backbone, f"{r.participation:g}", r.M,
                            r.V, r.seed, r.preset, *(f"{r.metrics[k]:.6g}" if k in r.metrics else "" for k in RUN_COLUMNS),
                            run_url(ui, r.experiment_id, r.run_id)])


def build_report(tracking_uri: str, experiments: list[str], out: str | Path, *, sweep: str = "latest", flow: bool = True,
                 data_stats: bool = True, include_unfinished: bool = False, mlflow_ui_url: str = DEFAULT_UI_URL) -> Report:
    out = Path(out)
    fig_dir = out / "figures"
    ui = ui_base(tracking_uri, mlflow_ui_url)
    sweeps = load_sweeps(tracking_uri, experiments, sweep, include_unfinished)  # before anything is written
    fig_dir.mkdir(parents=True, exist_ok=True)
    report = Report(out, out / "report.html", out / "report.md", out / "runs.csv")
    report.notes += [s.selection for s in sweeps if s.selection]
    sections = []
    for s in sweeps:
        sec = _section(tracking_uri, s, fig_dir, flow, data_stats, report, ui)
        report.tables[s.title] = sec.tables
        report.notes += sec.notes
        sections.append(sec)
    title = "FedRSU benchmark report"
    intro = [f"Generated {time.strftime('%Y-%m-%d %H:%M:%S')} from {tracking_uri}, experiments: {', '.join(experiments)}.",
             "Tables and figures: epe3d in cm, accs / accr / ratios in % (MLflow and runs.csv keep metres and fractions: "
             "seen/epe3d_m, seen/accs_frac); each cell is the mean ± sample std over the seeds of its runs; rounds are "
             "MLflow steps, from 0.",
             f"Method rows link to their runs in the MLflow UI at {ui}"
             + ("." if ui == tracking_uri.rstrip("/") else f" (start it: mlflow ui --backend-store-uri {tracking_uri} "
                                                           "--host 127.0.0.1 --port 5000; --mlflow-ui-url sets another address).")]
    report.html.write_text(html_page(title, intro, sections))
    report.markdown.write_text(markdown_page(title, intro, sections))
    write_runs_csv(sweeps, report.runs_csv, ui)
    return report


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m dashboards.report", description=__doc__.splitlines()[0],
                                epilog="example: python -m dashboards.report --experiment fedrsu-paper_gfl --out reports/gfl")
    p.add_argument("--experiment", action="append", required=True, metavar="NAME",
                   help="MLflow experiment (repeatable; one report section each), e.g. fedrsu-smoke")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (report.html, report.md, runs.csv, figures/)")
    p.add_argument("--tracking-uri", default=None, help="MLflow tracking URI (default: sqlite:///<cwd>/mlflow.db)")
    p.add_argument("--sweep", default="latest", metavar="latest|all|RUN_ID",
                   help="which sweep of each experiment: the latest (default), all pooled, or a parent run id")
    p.add_argument("--mlflow-ui-url", default=DEFAULT_UI_URL, metavar="URL",
                   help="where the MLflow UI of a sqlite/file store runs, for the links to the runs (default: "
                        f"{DEFAULT_UI_URL}, what the sweep's 'mlflow ui' command serves; an http store links to itself)")
    p.add_argument("--include-unfinished", action="store_true", help="also tabulate trials that did not finish")
    p.add_argument("--no-flow", action="store_true", help="skip the Fig. 7 flow picture (it runs the logged models)")
    p.add_argument("--no-data-stats", action="store_true",
                   help="skip what reads the shards: the dataset statistics and the zero-flow reference row")
    p.add_argument("--verbose", action="store_true", help="print the traceback of an error")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    uri = args.tracking_uri or S.default_tracking_uri(Path.cwd())

    def body() -> int:
        check_out_dir(args.out, "--out")
        check_tracking_store(uri)
        ui_base(uri, args.mlflow_ui_url)
        report = build_report(uri, args.experiment, args.out, sweep=args.sweep, flow=not args.no_flow,
                              data_stats=not args.no_data_stats, include_unfinished=args.include_unfinished,
                              mlflow_ui_url=args.mlflow_ui_url)
        for title, tables in report.tables.items():
            print(f"{title}: {', '.join(t.title for t in tables) or 'no tables'}")
        for note in report.notes:
            print(f"note: {note}")
        print(f"wrote {report.html}, {report.markdown}, {report.runs_csv} and {len(report.figures)} figures")
        return 0

    return run_cli(body, verbose=args.verbose, explain=lambda exc: store_error_message(exc, uri))


if __name__ == "__main__":
    sys.exit(main())
