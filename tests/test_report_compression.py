"""The report's communication columns, on a fixture store: a real SQLite MLflow store whose trial runs are written
through ``actors.tracking.TrialRun`` as a sweep writes them (per-round ``comm/bytes_up`` and the simulated clock,
then the summary), with hand-set results and a grid axis ``fl.compression.upload`` of codec specs.

- the generalization table has an "uploaded (MB)" column: ``summary/bytes_up`` / 10^6, mean ± std over seeds;
- a grid over ``fl.compression.upload`` gets a compact table per codec and method: seen epe3d (cm), uploaded MB and
  the simulated run time; a sweep with one codec (or none logged) gets none; the table is generic on the axis param;
- both are in the HTML and Markdown report.
"""
from __future__ import annotations

import pytest

from fedrsu.common import tracking_schema as S

# (codec spec, seed) -> (seen epe3d in m, bytes uploaded per round, simulated seconds per round)
RUNS = {("none", 0): (0.30, 4_000_000, 2.0), ("none", 1): (0.32, 4_000_000, 2.5),
        ("bf16", 0): (0.31, 2_000_000, 1.5), ("topk:0.1+int8", 0): (0.40, 100_000, 1.0)}
ROUNDS = 3


def write_runs(uri: str, root, experiment: str, runs: dict, axis: bool = True) -> None:
    from actors.tracking import TrialRun, prepare_experiment, start_parent_run

    exp_id = prepare_experiment(uri, experiment, root / "mlartifacts")
    parent = start_parent_run(uri, exp_id, f"sweep-{experiment}", {S.TAG_GRID: experiment}, {})
    for (codec, seed), (epe, up, dt) in runs.items():
        name = f"fedavg-{codec}-{seed}"
        tags = {S.TAG_ALGORITHM: "fedavg", S.TAG_BACKBONE: "flownet3d", S.TAG_PARTICIPATION_FRACTION: "1.0",
                S.TAG_SEED: str(seed), S.TAG_GRID: experiment, S.TAG_TRIAL: name}
        params = {"fl": {"algorithm": "fedavg", **({"compression": {"upload": codec}} if axis else {})}, "seed": seed}
        run = TrialRun(uri, exp_id, parent, name, tags=tags, params=params)
        for r in range(ROUNDS):
            run.log_metrics({S.ROUND: r, S.TRAIN_LOSS: 1.0, S.COMM_BYTES_UP: up, S.TIME_SIM_CLOCK_S: dt * (r + 1),
                             S.SEEN_EPE3D: epe + 0.01 * (ROUNDS - 1 - r), S.eval_metric(S.SEEN, "accs"): 0.5}, step=r)
        run.log_final({S.ROUND: ROUNDS - 1})
        run.finish()


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("compression_store")
    uri = S.default_tracking_uri(root)
    write_runs(uri, root, "cmp", RUNS)
    write_runs(uri, root, "one-codec", {k: v for k, v in RUNS.items() if k[0] == "none"})
    write_runs(uri, root, "no-axis", {k: v for k, v in RUNS.items() if k[0] == "none"}, axis=False)
    return uri, root


def _sweep(uri: str, experiment: str):
    from dashboards.runs import load_sweeps

    (sweep,) = load_sweeps(uri, [experiment])
    return sweep


def test_the_runs_summaries_hold_the_uploaded_bytes_and_the_simulated_time(store):
    uri, _ = store
    for run in _sweep(uri, "cmp").runs:
        codec, seed = run.params[S.PARAM_COMPRESSION_UPLOAD], int(run.tags[S.TAG_SEED])
        _, up, dt = RUNS[(codec, seed)]
        assert run.metrics[S.SUMMARY_BYTES_UP] == ROUNDS * up and run.metrics[S.SUMMARY_SIM_TIME_S] == ROUNDS * dt
        assert run.metrics[S.COMM_BYTES_UP] == up  # read back under its fedrsu key (MLflow holds zz/comm/bytes_up)


def test_generalization_table_has_the_uploaded_megabytes(store):
    from dashboards.paper_tables import UPLOAD_GROUP, UPLOAD_LABEL, generalization_table

    uri, _ = store
    table = generalization_table(_sweep(uri, "one-codec"))
    column = (UPLOAD_GROUP, "Full", UPLOAD_LABEL)
    assert table.columns[-1] == column
    cell = table.cell("FedRSU (FedAvg)", column)
    assert cell.values == pytest.approx((ROUNDS * 4.0, ROUNDS * 4.0)) and cell.text() == "12.00 ± 0.00"
    assert column[-1] and table.columns.index(column) not in (*table.bold_min, *table.bold_max)  # not ranked
    assert any("uploaded (MB)" in n and "summary/bytes_up" in n for n in table.notes)


def test_a_compression_axis_gets_its_table_per_codec(store):
    from dashboards.paper_tables import REFERENCE_ROW, SIM_TIME_LABEL, UPLOAD_LABEL, compression_table
    from dashboards.table_model import to_markdown

    uri, _ = store
    table = compression_table(_sweep(uri, "cmp"), reference={S.SEEN_EPE3D: 0.35})
    assert table.columns == [("seen epe3d (cm) ↓",), (UPLOAD_LABEL,), (SIM_TIME_LABEL,)]
    assert table.labels() == ["none · FedRSU (FedAvg)", "bf16 · FedRSU (FedAvg)", "topk:0.1+int8 · FedRSU (FedAvg)",
                              REFERENCE_ROW]
    none = [table.cell("none · FedRSU (FedAvg)", c).values for c in table.columns]
    assert none == [pytest.approx((30.0, 32.0)), pytest.approx((12.0, 12.0)), pytest.approx((6.0, 7.5))]
    assert table.cell("topk:0.1+int8 · FedRSU (FedAvg)", (UPLOAD_LABEL,)).values == pytest.approx((0.3,))
    md = to_markdown(table)
    assert "| none · FedRSU (FedAvg) | **31.00 ± 1.41** | 12.00 ± 0.00 | 6.75 ± 1.06 |" in md  # the best beating 35 cm
    assert "| topk:0.1+int8 · FedRSU (FedAvg) | 40.00 | 0.30 | 3.00 |" in md
    assert table.row_runs["bf16 · FedRSU (FedAvg)"] and table.warning() is None


def test_the_axis_table_is_generic_and_needs_two_values(store):
    from dashboards.paper_tables import axis_table, compression_table

    uri, _ = store
    assert compression_table(_sweep(uri, "one-codec")) is None and compression_table(_sweep(uri, "no-axis")) is None
    by_seed = axis_table(_sweep(uri, "one-codec"), "seed", "seeds", "Seeds")  # any param: here the seed
    assert by_seed.labels() == ["0 · FedRSU (FedAvg)", "1 · FedRSU (FedAvg)"]
    assert by_seed.cell("1 · FedRSU (FedAvg)", ("uploaded (MB)",)).values == pytest.approx((12.0,))
    assert by_seed.cell("0 · FedRSU (FedAvg)", ("seen epe3d (cm) ↓",)).values == pytest.approx((30.0,))
    mixed = axis_table(_sweep(uri, "cmp"), "seed", "seeds", "Seeds")  # seeds of different codecs never pool
    assert "0 · FedRSU (FedAvg) [upload bf16]" in mixed.labels() and len(mixed.labels()) == 4


def test_runs_of_different_codecs_are_rows_of_their_own_never_pooled_as_seeds(store):
    from dashboards.paper_tables import generalization_table

    uri, _ = store
    table = generalization_table(_sweep(uri, "cmp"))
    assert table.labels() == ["FedRSU (FedAvg) [upload none]", "FedRSU (FedAvg) [upload bf16]",
                              "FedRSU (FedAvg) [upload topk:0.1+int8]"]
    column = next(c for c in table.columns if "epe3d" in c[-1])
    assert table.cell("FedRSU (FedAvg) [upload none]", column).values == pytest.approx((30.0, 32.0))
    assert table.cell("FedRSU (FedAvg) [upload bf16]", column).values == pytest.approx((31.0,))


def test_the_report_shows_the_compression_table(store):
    from dashboards.report import build_report

    uri, root = store
    report = build_report(uri, ["cmp"], root / "report", flow=False, data_stats=False)
    keys = [t.key for t in report.tables["cmp"]]
    assert keys[:2] == ["generalization", "compression"]
    html, md = report.html.read_text(), report.markdown.read_text()
    for text in ("Upload compression", "uploaded (MB)", "topk:0.1+int8 · FedRSU (FedAvg)"):
        assert text in html and text in md


def _parent_run_id(uri: str, experiment: str) -> str:
    from mlflow.tracking import MlflowClient

    client = MlflowClient(uri)
    exp = client.get_experiment_by_name(experiment)
    (parent,) = [r for r in client.search_runs([exp.experiment_id]) if "mlflow.parentRunId" not in r.data.tags]
    return parent.info.run_id


def test_the_console_table_shows_the_setting_that_differs_between_trials(store):
    """The sweep's console table adds a column only for a setting its trials differ in: the codec of a compression
    grid (with '+ EF' where error feedback is on), the seed of a grid over seeds; never a constant one."""
    from dashboards.tables import comparison_table

    uri, _ = store
    header, _, *rows = comparison_table(uri, _parent_run_id(uri, "cmp")).splitlines()
    assert header.split()[:5] == ["algorithm", "backbone", "participation", "seed", "upload"]
    assert sorted(r.split()[4] for r in rows) == ["bf16", "none", "none", "topk:0.1+int8"]
    header, _, *rows = comparison_table(uri, _parent_run_id(uri, "one-codec")).splitlines()
    assert "upload" not in header.split() and header.split()[3] == "seed"
    assert sorted(r.split()[3] for r in rows) == ["0", "1"]
