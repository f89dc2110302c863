"""The report from a real small MLflow store: real in-process FL runs logged exactly as a trial logs
them (``TrialRun``: tags, params, per-round metrics, ``log_final``), then every paper table checked
against numbers read back from MLflow independently, the figures, and a headless-Chromium render."""
from __future__ import annotations

import html
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from mlflow.tracking import MlflowClient

from fedrsu.common import tracking_schema as S
from conftest import tiny_config

pytestmark = pytest.mark.slow

GFL = [  # (algorithm, participation, seed)
    ("central", 1.0, 0), ("local", 1.0, 0), ("local", 1.0, 1), ("fedavg", 1.0, 0), ("fedavg", 1.0, 1), ("fedavg", 0.5, 0)]
DIMS = [  # (backbone, M, V)
    ("flownet3d", 0, 0), ("flownet3d", 1, 0), ("flownet3d", 0, 1), ("flowstep3d", 0, 0)]
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run"]


def record_run(uri: str, exp_id: str, parent: str, cfg, name: str, grid: str) -> str:
    """Run one experiment in process and log it the way ``actors.trial.fedrsu_trial`` does."""
    from actors.tracking import TrialRun
    from actors.trial import trial_tags
    from fedrsu.runs.in_process import in_process_experiment

    run = TrialRun(uri, exp_id, parent, name, tags=trial_tags(cfg, grid, name), params=cfg.to_dict())
    run.log_dict(cfg.to_dict(), "config.yaml")
    exp = in_process_experiment(cfg)
    for metrics in exp.rounds():
        run.log_metrics(metrics, step=metrics["round"])
    if exp.algorithm.upload == "none":
        models = {f"client/{c}": p for c, p in exp.executor.personal_params(list(exp.plan.population)).items()}
    else:
        models = {"global": exp.state.params}
    run.log_final(metrics, models)
    run.finish()
    exp.close()
    return run.run_id


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    from actors.tracking import prepare_experiment, start_parent_run
    from fedrsu.common.tracking_schema import default_tracking_uri

    root = tmp_path_factory.mktemp("report_store")
    uri = default_tracking_uri(root)
    ids = {}
    exp = prepare_experiment(uri, "rep-gfl", root / "mlartifacts")
    parent = start_parent_run(uri, exp, "sweep-rep-gfl", {"grid": "rep-gfl", "preset": "tiny"}, {})
    for alg, part, seed in GFL:
        cfg = tiny_config(fl={"algorithm": alg, "participation": part, "rounds": 2}, seed=seed, data={"num_points": 128})
        ids[(alg, part, seed)] = record_run(uri, exp, parent, cfg, f"{alg}-{part:g}-{seed}", "rep-gfl")
    exp2 = prepare_experiment(uri, "rep-dims", root / "mlartifacts")
    parent2 = start_parent_run(uri, exp2, "sweep-rep-dims", {"grid": "rep-dims"}, {})
    for backbone, m, v in DIMS:
        cfg = tiny_config(model={"backbone": backbone}, loss={"multimodal_clients": m}, fl={"rounds": 1},
                          data={"num_points": 128, "vehicle_clients": v, "unseen_clients": []})
        ids[(backbone, m, v)] = record_run(uri, exp2, parent2, cfg, f"{backbone}-M{m}-V{v}", "rep-dims")
    MlflowClient(uri).set_terminated(parent)
    return uri, ids, root


@pytest.fixture(scope="module")
def report(store):
    from dashboards.report import build_report

    uri, _, root = store
    return build_report(uri, ["rep-gfl", "rep-dims"], root / "report")


def final(uri: str, run_id: str) -> dict[str, float]:
    return S.metric_keys(MlflowClient(uri).get_run(run_id).data.metrics)


def mean_std(values):
    return float(np.mean(values)), (float(np.std(values, ddof=1)) if len(values) > 1 else 0.0)


def test_trial_run_artifacts_and_summary(store):
    from fedrsu.common.tracking_schema import read_client_table
    from fedrsu.fl.evaluate import client_metrics

    uri, ids, root = store
    client = MlflowClient(uri)
    run_id = ids[("fedavg", 1.0, 0)]
    paths = {a.path for a in client.list_artifacts(run_id)} | {a.path for a in client.list_artifacts(run_id, "model")}
    assert {"config.yaml", "client_metrics.csv", "client_metrics.json", "model/global.npz"} <= paths
    table = read_client_table(Path(client.download_artifacts(run_id, "client_metrics.csv", str(root))).read_text())
    expected = client_metrics(final(uri, run_id))
    assert set(table) == set(expected) == {"dair_v2x/yizhuang02", "dair_v2x/yizhuang06", "ips300/PC1"}
    for cid, values in expected.items():
        assert table[cid] == pytest.approx(values, rel=1e-5)
    metrics = final(uri, run_id)
    seen = [m.value for m in client.get_metric_history(run_id, "seen/epe3d")]
    assert metrics["summary/best_seen_epe3d"] == pytest.approx(min(seen)) and metrics["summary/rounds"] == 2
    local = ids[("local", 1.0, 0)]
    assert client.get_run(local).data.tags["fedrsu.models"] == "client/dair_v2x/yizhuang02,client/dair_v2x/yizhuang06,client/ips300/PC1"


def test_generalization_table_matches_the_runs(store, report):
    uri, ids, _ = store
    gen = next(t for t in report.tables["rep-gfl"] if t.key == "generalization")
    assert gen.labels() == ["Central Learning", "Local Learning", "FedRSU (FedAvg)", "Zero flow (f = 0, reference)"]
    assert ("On Unseen Clients", "Partial", "accr (%) ↑") in gen.columns and len(gen.columns) == 12 + 2
    uploaded = gen.cell("FedRSU (FedAvg)", ("Communication", "Full", "uploaded (MB)"))  # summary/bytes_up in MB
    want = [final(uri, ids[("fedavg", 1.0, s)])["summary/bytes_up"] / 1e6 for s in (0, 1)]
    assert uploaded.values == pytest.approx(tuple(want)) and min(want) > 0
    assert gen.cell("Local Learning", ("Communication", "Full", "uploaded (MB)")).values == (0.0, 0.0)  # it sends nothing
    assert gen.cell("Central Learning", ("Communication", "Full", "uploaded (MB)")) is None  # pools raw points, not FL
    for ev in ("seen", "unseen"):
        title = "On Seen Clients" if ev == "seen" else "On Unseen Clients"
        for metric, label in (("epe3d", "epe3d (cm) ↓"), ("accs", "accs (%) ↑"), ("accr", "accr (%) ↑")):
            full = gen.cell("FedRSU (FedAvg)", (title, "Full", label))
            mean, std = mean_std([100 * final(uri, ids[("fedavg", 1.0, s)])[f"{ev}/{metric}"] for s in (0, 1)])
            assert (full.mean, full.std, len(full.values)) == (pytest.approx(mean), pytest.approx(std), 2)
            partial = gen.cell("FedRSU (FedAvg)", (title, "Partial", label))
            assert partial.mean == pytest.approx(100 * final(uri, ids[("fedavg", 0.5, 0)])[f"{ev}/{metric}"])
            central = gen.cell("Central Learning", (title, "Partial", label))  # repeated full value, marked
            assert central.note == "†" and central.values == gen.cell("Central Learning", (title, "Full", label)).values
    text = (report.markdown).read_text()
    assert f"{gen.cell('FedRSU (FedAvg)', ('On Seen Clients', 'Full', 'epe3d (cm) ↓')).text()}" in text


def test_zero_flow_reference_is_scored_on_the_evaluation_points():
    """The reference row re-draws the evaluation's points: a model whose output layer is zero, evaluated
    by the real client code, gives exactly the same metrics."""
    from fedrsu.common import params as P
    from fedrsu.sceneflow.model import build_model
    from fedrsu.rsu.client import RSUClient
    from fedrsu.fl.plan import ClientSpec

    from dashboards.evaluation_points import zero_flow_metrics

    cfg = tiny_config(data={"num_points": 128})
    cid = "ips300/PC1"
    params = P.get_params(build_model(cfg))
    params = {k: (np.zeros_like(v) if k.startswith("head.1.") else v) for k, v in params.items()}
    real = RSUClient(ClientSpec(cid, (), cid), cfg).evaluate(params).sums.means()
    mine = zero_flow_metrics(cfg, [cid])
    assert real["epe3d"] > 0.01
    for k in ("epe3d", "accs", "accr", "outliers", "epe3d_dyn"):
        assert mine[k] == pytest.approx(real[k], rel=1e-6), k


def test_personalization_table_improved_ratio_against_local_of_the_same_seed(store, report):
    from dashboards.paper_tables import CLIENT_REFERENCE_ROW

    uri, ids, _ = store
    pfl = next(t for t in report.tables["rep-gfl"] if t.key == "personalization")
    assert pfl.labels() == ["Central Learning", "Local Learning", "FedRSU (FedAvg) [full]", "FedRSU (FedAvg) [partial 0.5]",
                            CLIENT_REFERENCE_ROW]
    assert pfl.cell("Local Learning", ("epe3d (cm) ↓", "Imp. (%) ↑")) is None
    ratios, means = [], []
    for seed in (0, 1):
        mine, base = final(uri, ids[("fedavg", 1.0, seed)]), final(uri, ids[("local", 1.0, seed)])
        clients = sorted({k.split("/")[1] + "/" + k.split("/")[2] for k in mine if k.startswith("client/") and k.endswith("/epe3d")})
        ratios.append(100 * np.mean([mine[f"client/{c}/epe3d"] < base[f"client/{c}/epe3d"] for c in clients]))
        means.append(100 * np.mean([mine[f"client/{c}/epe3d"] for c in clients]))
    imp = pfl.cell("FedRSU (FedAvg) [full]", ("epe3d (cm) ↓", "Imp. (%) ↑"))
    assert imp.values == pytest.approx(tuple(ratios))
    assert pfl.cell("FedRSU (FedAvg) [full]", ("epe3d (cm) ↓", "Mean")).values == pytest.approx(tuple(means))


def test_dimension_tables_m_v_and_backbones(store, report):
    uri, ids, _ = store
    tables = {t.key: t for t in report.tables["rep-dims"]}
    assert {"generalization", "personalization", "multimodal", "vehicles", "backbones", "dataset"} <= set(tables)
    mm = tables["multimodal"]
    assert mm.columns == [("M=1",), ("M=0",)]
    row = "FedRSU (FedAvg) [FlowNet3D; V=0]"
    for m in (0, 1):
        expected = 100 * final(uri, ids[("flownet3d", m, 0)])["pfl/epe3d_mean"]
        assert mm.cell(row, (f"M={m}",)).values == pytest.approx((expected,))
    assert mm.cell("FedRSU (FedAvg) [FlowStep3D; V=0]", ("M=1",)) is None
    veh = tables["vehicles"]
    assert veh.columns == [("V=0",), ("V=1",)]
    assert veh.cell("FedRSU (FedAvg) [FlowNet3D]", ("V=1",)).values == pytest.approx(
        (100 * final(uri, ids[("flownet3d", 0, 1)])["pfl/epe3d_mean"],))
    bb = tables["backbones"]
    assert "FedRSU (FedAvg) [V=0] + FlowStep3D" in bb.labels()
    assert bb.cell("FedRSU (FedAvg) [V=0] + FlowStep3D", ("accr (%) ↑",)).values == pytest.approx(
        (100 * final(uri, ids[("flowstep3d", 0, 0)])["pfl/accr_mean"],))
    assert "dair_v2x/yizhuang02" in " ".join(tables["dataset"].labels()) and "vehicle/yizhuang06" in " ".join(tables["dataset"].labels())


def test_report_files_figures_and_flow_picture(store, report):
    html = report.html.read_text()
    total_tables = sum(len(t) for t in report.tables.values())
    assert html.count("<table>") == total_tables
    for src in re.findall(r"<img src='([^']+)'", html):
        assert (report.out / src).stat().st_size > 5000, src
    names = {p.name for p in report.figures}
    assert {"rep_gfl_convergence.png", "rep_gfl_clients.png", "rep_gfl_flow.png", "rep_gfl_data_properties.png"} <= names
    assert "Central Learning" in html and "Local Learning" in html and "FedRSU (FedAvg)" in html  # Fig. 7 panels
    rows = report.runs_csv.read_text().splitlines()
    assert len(rows) == 1 + len(GFL) + len(DIMS)


def test_flow_picture_scores_match_evaluation(store):
    """The Fig. 7 panel of the FedAvg run re-runs its final model on a test pair with the evaluation's points."""
    from dashboards.flow_figure import figure_client, figure_sample, load_params, predict
    from dashboards.runs import load_sweeps, run_config

    uri, ids, root = store
    sweep = load_sweeps(uri, ["rep-gfl"])[0]
    run = next(r for r in sweep.runs if r.run_id == ids[("fedavg", 1.0, 0)])
    client = MlflowClient(uri)
    cfg = run_config(client, run)
    assert cfg.fl.algorithm == "fedavg" and cfg.data.num_points == 128
    cid = figure_client(cfg)
    sample = figure_sample(cfg, cid)
    pred = predict(cfg, load_params(client, run, "global"), sample)
    epe = np.linalg.norm(pred - sample["flow"], axis=1).mean()
    assert 0 < epe < 5 and pred.shape == sample["pc1"].shape


def test_report_cli_and_missing_experiment(store, tmp_path, capsys):
    from dashboards.report import main

    uri, ids, _ = store
    assert main(["--experiment", "rep-gfl", "--tracking-uri", uri, "--out", str(tmp_path / "r"), "--no-flow",
                 "--no-data-stats"]) == 0
    out = capsys.readouterr().out
    assert "Generalization, Personalization" in out and (tmp_path / "r" / "report.html").exists()
    parent = MlflowClient(uri).get_run(ids[("fedavg", 1.0, 0)]).data.tags["mlflow.parentRunId"]
    assert f"note: showing sweep {parent} (sweep-rep-gfl, started " in out and "skipped" not in out
    assert main(["--experiment", "nope", "--tracking-uri", uri, "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "no MLflow experiment 'nope'" in err and "rep-gfl" in err
    assert err.count("\n") == 1 and err.startswith("error: ") and not (tmp_path / "x").exists()


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")


def test_html_report_renders_in_headless_chromium(report, tmp_path, request):
    browser = _chromium()
    if browser is None:
        pytest.skip("chromium is not installed (Debian: apt-get install -y chromium; .ci/run installs it)")
    from PIL import Image

    shot = Path(request.config.rootpath) / "build" / "test-output" / "report_screenshot.png"  # git-ignored
    shot.parent.mkdir(parents=True, exist_ok=True)
    base = [browser, *CHROMIUM_FLAGS, f"--user-data-dir={tmp_path / 'profile'}"]
    url = report.html.resolve().as_uri()
    dom = subprocess.run([*base, "--dump-dom", url], capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0, dom.stderr[-2000:]
    assert dom.stdout.count("<table>") == sum(len(t) for t in report.tables.values())
    assert "Generalization" in dom.stdout and "Personalization" in dom.stdout
    out = subprocess.run([*base, "--window-size=1400,2600", f"--screenshot={shot}", url], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0 and shot.exists(), out.stderr[-2000:]
    img = np.asarray(Image.open(shot).convert("RGB")).astype(int)
    assert img.shape[:2] == (2600, 1400)
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 200  # text, tables and plots, not a blank page
    blue = (img[..., 2] > 150) & (img[..., 0] < 90) & (img[..., 1] < 140)
    assert blue.sum() > 500  # the figures' blue (tab:blue curves and bars) rendered
    print(f"screenshot: {shot}")


# --------------------------------------------------------------------------- the report tells the truth (issue 30)
def _bold(table) -> dict[str, set[int]]:
    """Row label -> the columns rendered bold."""
    from dashboards.table_model import _texts

    return {label: {j for j, s in enumerate(texts) if s.startswith("**")} for label, texts in _texts(table)}


def _generalization(store, reference):
    from dashboards.paper_tables import generalization_table
    from dashboards.runs import load_sweeps

    uri, _, _ = store
    return generalization_table(load_sweeps(uri, ["rep-gfl"])[0], reference)


def test_no_bold_and_a_warning_when_every_method_loses_to_zero_flow(store):
    from dashboards.paper_tables import REFERENCE_ROW
    from dashboards.table_model import to_html, to_markdown

    unbeatable = {f"{ev}/{m}": (0.0 if m == "epe3d" else 1.0) for ev in ("seen", "unseen") for m in ("epe3d", "accs", "accr")}
    gen = _generalization(store, unbeatable)
    assert gen.reference == REFERENCE_ROW and not any(_bold(gen).values())
    line = "Every method is worse than predicting zero flow on every column of this table"
    assert line in gen.warning()
    page = to_html(gen)
    assert page.index(line) < page.index("<table>") and "<b>" not in page.split("<tbody>")[1]
    md = to_markdown(gen)
    assert md.index(line) < md.index("| Method") and "**" not in md.split("| Method")[1].split("\n\n")[0]


def test_bold_only_where_a_method_beats_zero_flow(store):
    col = ("On Seen Clients", "Full", "epe3d (cm) ↓")
    probe = _generalization(store, None)
    j = probe.columns.index(col)
    means = sorted((cells[j].mean, label) for label, cells in probe.rows if not label.startswith("Central"))
    (best, winner), (second, _) = means[0], means[1]
    assert best < second
    reference = {f"{ev}/{m}": (0.0 if m == "epe3d" else 1.0) for ev in ("seen", "unseen") for m in ("epe3d", "accs", "accr")}
    reference["seen/epe3d"] = (best + second) / 2 / 100  # metres: only `winner` beats it in this column
    gen = _generalization(store, reference)
    bold = _bold(gen)
    assert j in bold[winner] and not any(j in cols for label, cols in bold.items() if label != winner)
    for k, column in enumerate(gen.columns):  # every other column: bold only if its best beats the reference
        if column[0] == "On Unseen Clients":
            assert not any(k in cols for cols in bold.values()), column
    warning = gen.warning()
    assert warning.startswith("Every method is worse than predicting zero flow on ") and "On Unseen Clients / Full" in warning
    assert "On Seen Clients / Full: epe3d" not in warning


def _backbones(store, client_reference):
    from dashboards.paper_tables import backbone_table
    from dashboards.runs import load_sweeps

    uri, _, _ = store
    return backbone_table(load_sweeps(uri, ["rep-dims"])[0], client_reference)


UNBEATABLE_PER_CLIENT = {"epe3d_mean": 0.0, "epe3d_std": 0.0, "accs_mean": 1.0, "accs_std": 0.0, "accr_mean": 1.0,
                         "accr_std": 0.0}


def test_per_client_tables_have_a_zero_flow_row_scored_on_each_clients_test_points(store, report):
    """The personalization, M, V and backbone tables end with the per-client zero-flow row: mean (and, in the
    personalization table, std) over the row's clients of each client's own f = 0 metric, scored on the points the
    runs were evaluated on; per column in the V table, whose columns have other clients."""
    from dashboards.evaluation_points import zero_flow_metrics
    from dashboards.paper_tables import CLIENT_REFERENCE_ROW
    from dashboards.runs import load_sweeps, run_config

    uri, ids, _ = store
    tables = {t.key: t for t in report.tables["rep-dims"]}
    (sweep,) = load_sweeps(uri, ["rep-dims"])
    runs = {r.run_id: r for r in sweep.runs}
    for key in ("personalization", "multimodal", "vehicles", "backbones"):
        assert tables[key].labels()[-1] == CLIENT_REFERENCE_ROW == tables[key].reference, key
    client = MlflowClient(uri)
    for v in (0, 1):
        run = runs[ids[("flownet3d", 0, v)]]
        cfg = run_config(client, run)
        per_client = [zero_flow_metrics(cfg, [cid]) for cid in sorted(run.clients())]
        want = [100 * m["epe3d"] for m in per_client if m]
        assert len(want) >= 2
        assert tables["vehicles"].cell(CLIENT_REFERENCE_ROW, (f"V={v}",)).values == pytest.approx((np.mean(want),))
        if v == 0:
            pers = tables["personalization"]
            assert pers.cell(CLIENT_REFERENCE_ROW, ("epe3d (cm) ↓", "Mean")).values == pytest.approx((np.mean(want),))
            assert pers.cell(CLIENT_REFERENCE_ROW, ("epe3d (cm) ↓", "Std.")).values == pytest.approx((np.std(want),))
            assert pers.cell(CLIENT_REFERENCE_ROW, ("epe3d (cm) ↓", "Imp. (%) ↑")) is None
            assert tables["backbones"].cell(CLIENT_REFERENCE_ROW, ("epe3d (cm) ↓",)).values == pytest.approx((np.mean(want),))
    assert CLIENT_REFERENCE_ROW in report.html.read_text()


def test_per_client_table_no_bold_and_a_warning_when_every_method_loses_to_zero_flow(store):
    from dashboards.paper_tables import CLIENT_REFERENCE_ROW
    from dashboards.table_model import to_html, to_markdown

    table = _backbones(store, lambda run: UNBEATABLE_PER_CLIENT)
    assert table.reference == CLIENT_REFERENCE_ROW and table.labels()[-1] == CLIENT_REFERENCE_ROW
    assert not any(_bold(table).values())
    line = f"Every method is worse than predicting zero flow on every column of this table (row '{CLIENT_REFERENCE_ROW}')."
    assert table.warning() == line
    page = to_html(table)
    assert page.index(html.escape(line)) < page.index("<table>") and "<b>" not in page.split("<tbody>")[1]
    md = to_markdown(table)
    assert md.index(line) < md.index("| Base method") and md.count(line) == 1
    assert "only where it beats the zero-flow row" in md


def test_per_client_table_bold_only_where_a_method_beats_zero_flow(store):
    probe = _backbones(store, None)
    assert probe.reference is None and any(_bold(probe).values())  # no reference: the best is bold
    means = sorted((cells[0].mean, label) for label, cells in probe.rows if not label.startswith("Central"))
    (best, winner), (second, _) = means[0], means[1]
    assert best < second
    reference = {**UNBEATABLE_PER_CLIENT, "epe3d_mean": (best + second) / 2 / 100}  # metres: only `winner` beats it
    table = _backbones(store, lambda run: reference)
    bold = _bold(table)
    assert bold[winner] == {0} and not any(cols for label, cols in bold.items() if label != winner)
    warning = table.warning()
    assert warning == f"Every method is worse than predicting zero flow on accs, accr (row '{table.reference}')."


def test_convergence_has_the_zero_flow_line_and_a_band_only_with_several_seeds(store):
    from matplotlib.collections import PolyCollection

    from dashboards.figures import ROUND_AXIS, ZERO_FLOW_LABEL, convergence_plot
    from dashboards.runs import load_sweeps

    uri, _, _ = store
    one_seed, two_seeds = load_sweeps(uri, ["rep-dims"])[0], load_sweeps(uri, ["rep-gfl"])[0]
    fig = convergence_plot(uri, one_seed, {"seen/epe3d": 0.25})
    epe = next(ax for ax in fig.axes if ax.get_title().startswith("seen clients epe3d"))
    zero = [ln for ln in epe.get_lines() if ln.get_label() == ZERO_FLOW_LABEL]
    assert len(zero) == 1 and list(zero[0].get_ydata()) == pytest.approx([25.0, 25.0])
    assert not any(isinstance(c, PolyCollection) for ax in fig.axes for c in ax.collections)  # one seed: no band
    assert epe.get_xlabel() == ROUND_AXIS and min(min(ln.get_xdata()) for ln in epe.get_lines() if ln not in zero) == 0
    assert ZERO_FLOW_LABEL in [t.get_text() for t in fig.legends[0].get_texts()]
    assert fig.legends[0].get_texts()[0].get_fontsize() >= 9
    banded = convergence_plot(uri, two_seeds)
    assert any(isinstance(c, PolyCollection) for ax in banded.axes for c in ax.collections)  # FedAvg, Local: 2 seeds
    assert "band: min-max over seeds" in banded.texts[0].get_text() and "no band" in fig.texts[0].get_text()


def test_dataset_table_marks_unseen_clients_and_clients_without_test_split(report):
    gfl = next(t for t in report.tables["rep-gfl"] if t.key == "dataset")
    unseen = next(label for label in gfl.labels() if "campus/rsu1" in label)
    assert unseen.endswith("[unseen]") and gfl.cell(unseen, ("train pairs",)) is None
    assert gfl.cell(next(x for x in gfl.labels() if "ips300/PC1" in x), ("train pairs",)).mean > 0
    assert any("held out from training" in n and "campus/rsu1" in n for n in gfl.notes)
    dims = next(t for t in report.tables["rep-dims"] if t.key == "dataset")
    vehicle = next(label for label in dims.labels() if "vehicle/yizhuang06" in label)
    assert "[no test split]" in vehicle and "[unseen]" not in vehicle
    assert any("no test split" in n and "vehicle/yizhuang06" in n for n in dims.notes)
    assert not any("[no test split]" in x for x in gfl.labels())
    assert "vehicle/yizhuang06 has no test split and therefore no bar" in report.html.read_text()


def test_method_rows_link_to_their_runs_and_csv_names_units(store, report, tmp_path, capsys):
    import csv

    from dashboards.report import main

    uri, ids, _ = store
    exp = MlflowClient(uri).get_experiment_by_name("rep-gfl").experiment_id
    gen = next(t for t in report.tables["rep-gfl"] if t.key == "generalization")
    urls = [url for _, url in gen.links["FedRSU (FedAvg)"]]
    expected = {f"http://127.0.0.1:5000/#/experiments/{exp}/runs/{ids[('fedavg', p, s)]}" for p, s in ((1.0, 0), (1.0, 1), (0.5, 0))}
    assert set(urls) == expected
    assert gen.links["Central Learning"] == [("MLflow run", f"http://127.0.0.1:5000/#/experiments/{exp}/runs/{ids[('central', 1.0, 0)]}")]
    assert "Zero flow (f = 0, reference)" not in gen.links
    page = report.html.read_text()
    assert all(f"<a class='run' href='{u}'>" in page for u in expected)
    assert f"(http://127.0.0.1:5000/#/experiments/{exp}/runs/{ids[('central', 1.0, 0)]})" in report.markdown.read_text()
    with report.runs_csv.open() as f:
        rows = list(csv.DictReader(f))
    assert {"seen/epe3d_m", "seen/accs_frac", "unseen/accr_frac", "pfl/epe3d_mean_m", "summary/train_time_s"} <= set(rows[0])
    row = next(r for r in rows if r["run_id"] == ids[("fedavg", 1.0, 0)])
    assert float(row["seen/epe3d_m"]) == pytest.approx(final(uri, ids[("fedavg", 1.0, 0)])["seen/epe3d"], rel=1e-5)
    assert row["mlflow_url"].endswith(f"/runs/{ids[('fedavg', 1.0, 0)]}")
    out = tmp_path / "r"
    assert main(["--experiment", "rep-gfl", "--tracking-uri", uri, "--out", str(out), "--no-flow", "--no-data-stats",
                 "--mlflow-ui-url", "http://head:5001/"]) == 0
    assert f"href='http://head:5001/#/experiments/{exp}/runs/{ids[('central', 1.0, 0)]}'" in (out / "report.html").read_text()
    capsys.readouterr()
    assert main(["--experiment", "rep-gfl", "--tracking-uri", uri, "--out", str(tmp_path / "bad"),
                 "--mlflow-ui-url", "head:5001"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: not an http(s) URL of the MLflow UI, --mlflow-ui-url head:5001") and err.count("\n") == 1
    assert not (tmp_path / "bad").exists()


def test_an_http_store_links_to_its_own_ui():
    from dashboards.run_links import run_url, ui_base

    assert ui_base("http://head:5000/", "http://ignored:1") == "http://head:5000"
    assert ui_base("sqlite:////tmp/mlflow.db") == "http://127.0.0.1:5000"
    assert run_url(ui_base("https://mlflow.lab"), "7", "abc") == "https://mlflow.lab/#/experiments/7/runs/abc"
