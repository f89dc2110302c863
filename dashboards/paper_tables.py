"""The FedRSU paper's result tables, built from a sweep's trial runs.

- :func:`generalization_table`: Tables 2/3 (seen / unseen clients x full / partial
  participation x epe3d, accs, accr), the global model on the union of the clients' test data.
- :func:`personalization_table`: Tables 4/6 (mean and std over clients of each client's final
  metric, and the improved ratio: the share of clients better than in the Local run of the
  same seed and setting).
- :func:`multimodal_table` / :func:`vehicle_table` / :func:`backbone_table`: Tables 5, 8, 7,
  the per-client mean (the paper's numbers there equal its Table 6 means).
- :func:`compression_table` (not in the paper): seen epe3d, uploaded MB and simulated run time per value of a
  grid's ``fl.compression.upload`` axis (:func:`axis_table` does it for any axis param). The generalization
  table has an "uploaded (MB)" column too, where the runs logged ``summary/bytes_up``.

Each table ends with the zero-flow row (f = 0, predicting no motion, on the same test points): the union reference
in the generalization table, the per-client one (mean and std over the same clients of each client's own f = 0
metric, ``client_reference``) in the others. Bold marks a column's best method only where it beats that row; a
table in which no method does says so above it (:class:`~dashboards.table_model.Table`).

Every cell is mean ± sample std over the seeds of the runs it summarises; epe3d is in cm and
accs, accr and ratios in %, as in the paper. A row is a method; the setting dimensions that
vary within the sweep (multi-modal M, backbone, vehicles V, hyperparameters, scale preset)
are added to its label, the ones a table pivots on become its columns. Methods are named and
ordered as the algorithm registry says (``register_algorithm(display=..., order=...)``).
"""
from __future__ import annotations

import json

from collections import defaultdict
from functools import lru_cache
from typing import Callable, Mapping, Optional

from fedrsu.common import tracking_schema as S
from fedrsu.fl.evaluate import improved_ratio
from fedrsu.fl.metric_sums import personalized_summary

from dashboards.runs import Sweep, TrialRecord
from dashboards.table_model import Cell, Table

METRICS = (("epe3d", "epe3d (cm) ↓"), ("accs", "accs (%) ↑"), ("accr", "accr (%) ↑"))
SCALE = 100.0  # m -> cm; fractions -> %
BACKBONES = {"flowstep3d": "FlowStep3D", "pointpwc": "PointPWC-Net", "flownet3d": "FlowNet3D"}
SEEDS_NOTE = "Cells: mean ± sample std over seeds (one value: one seed)."
REPEAT_NOTE = ("† participation does not apply to this method (pooled data, or no communication): its full-participation "
               "value is repeated, as in the paper.")


@lru_cache(maxsize=None)
def _entry(algorithm: str):
    """The registry entry of ``algorithm``; None for a name this checkout does not register."""
    from fedrsu.fl.algorithms import algorithm_entry
    from fedrsu.common.configtools import ConfigError

    try:
        return algorithm_entry(algorithm)
    except ConfigError:
        return None


def display_name(algorithm: str) -> str:
    """The paper's name of a method (the registry's ``display``; the name itself if unregistered)."""
    entry = _entry(algorithm)
    return entry.display if entry is not None and entry.display else algorithm


def method_order(algorithm: str) -> tuple[int, int]:
    """Sort key of the paper's table order (the registry's ``order``); unregistered names go last."""
    entry = _entry(algorithm)
    return (0, entry.order) if entry is not None else (1, 0)


@lru_cache(maxsize=None)
def participation_free(algorithm: str) -> bool:
    """Central (one pooled client) and Local (no communication) do not depend on participation."""
    from fedrsu.fl.algorithms import build_algorithm

    try:
        alg = build_algorithm(algorithm, {})
    except Exception:  # noqa: BLE001 - an algorithm unknown to this checkout: assume it depends on participation
        return False
    return alg.pooled_data or alg.upload == "none"


def method_name(algorithm: str, mm: str = "") -> str:
    """Paper row names: 'Central Learning', 'Local Learning + M.M.', 'FedRSU (FedAvg + M.M.)' (baselines
    by their display name, federated methods inside 'FedRSU (...)')."""
    entry = _entry(algorithm)
    name = display_name(algorithm) + (f" + {mm}" if mm else "")
    return name if entry is not None and entry.kind == "baseline" else f"FedRSU ({name})"


def _sort_key(r: TrialRecord) -> tuple:
    a = r.algorithm
    return (method_order(a), a, r.M, r.backbone, r.V, r.hparams(), r.preset, -r.participation)


def compression_value(r: TrialRecord) -> str:
    """A run's ``fl.compression`` as a row value (:func:`~fedrsu.common.tracking_schema.compression_label`)."""
    return S.compression_label(r.params)


class Labeller:
    """Row labels showing exactly the setting dimensions that vary among the runs."""

    DIMS: dict[str, Callable[[TrialRecord], object]] = {
        "M": lambda r: r.M, "backbone": lambda r: r.backbone, "V": lambda r: r.V, "preset": lambda r: r.preset,
        "compression": lambda r: compression_value(r)}
    DIM_PARAMS = {"compression": S.PARAM_COMPRESSION_UPLOAD}  # a dimension an axis table has as its rows

    def __init__(self, runs: list[TrialRecord], hidden: tuple[str, ...] = ()):
        self.show = {d for d, f in self.DIMS.items() if d not in hidden and len({f(r) for r in runs}) > 1}
        nonzero_m = {r.M for r in runs if r.M > 0}
        self.m_values = "M" not in hidden and len(nonzero_m) > 1
        self.mm = "M" not in hidden and bool(nonzero_m)
        hparams, fractions = defaultdict(set), defaultdict(set)
        for r in runs:
            hparams[r.algorithm].add(r.hparams())
            fractions[r.algorithm].add(r.participation)
        self.hp_vary = {a for a, hs in hparams.items() if len(hs) > 1}  # per algorithm: only where it differs
        self.part_vary = set() if "participation" in hidden else {a for a, fs in fractions.items() if len(fs) > 1}

    def __call__(self, r: TrialRecord) -> str:
        mm = ""
        if self.mm and r.M > 0:
            mm = f"M.M. (M={r.M})" if self.m_values else "M.M."
        label = method_name(r.algorithm, mm)
        extra = []
        if r.algorithm in self.hp_vary:
            extra.append(", ".join(f"{k}={v}" for k, v in r.hparams()) or "defaults")
        if "backbone" in self.show:
            extra.append(BACKBONES.get(r.backbone, r.backbone))
        if "V" in self.show:
            extra.append(f"V={r.V}")
        if "preset" in self.show:
            extra.append(f"preset {r.preset}")
        if "compression" in self.show:
            extra.append(f"upload {compression_value(r)}")
        if r.algorithm in self.part_vary:
            extra.append("full" if r.participation >= 1 else f"partial {r.participation:g}")
        tuned = r.tags.get(S.TAG_TUNED)
        if tuned:  # a search's rerun: the values the search chose for the method
            extra.append("tuned " + ", ".join(f"{k.rsplit('.', 1)[-1]}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
                                              for k, v in sorted(json.loads(tuned).items())))
        return label + (f" [{'; '.join(extra)}]" if extra else "")


def group_runs(runs: list[TrialRecord], label: Callable[[TrialRecord], str]) -> dict[str, list[TrialRecord]]:
    groups: dict[str, list[TrialRecord]] = {}
    for r in sorted(runs, key=_sort_key):
        groups.setdefault(label(r), []).append(r)
    return groups


def add_row(table: Table, name: str, cells: list[Cell | None], runs: list[TrialRecord]) -> None:
    """A method row and the runs behind it (the report links them)."""
    table.rows.append((name, cells))
    table.row_runs[name] = [r.run_id for r in runs]


def _cell(values: list[float], note: str = "") -> Cell | None:
    return Cell(tuple(values), note) if values else None


def _metric(runs: list[TrialRecord], key: str, note: str = "") -> Cell | None:
    return _cell([SCALE * r.metrics[key] for r in runs if key in r.metrics], note)


def _part_name(frac: float, partials: list[float]) -> str:
    if frac >= 1.0:
        return "Full"
    return "Partial" if len(partials) == 1 else f"Partial ({frac:g})"


REFERENCE_ROW = "Zero flow (f = 0, reference)"
CLIENT_REFERENCE_ROW = "Zero flow (f = 0, per-client reference)"
UPLOAD_GROUP, UPLOAD_LABEL, SIM_TIME_LABEL = "Communication", "uploaded (MB)", "simulated run time (s)"
UPLOAD_NOTE = ("uploaded (MB): what the clients sent the server over the whole run (summary/bytes_up, 10^6 bytes); "
               "none for Central Learning, which pools the clients' raw points in one place instead.")
NOT_SET = "(not set)"  # an axis param a run did not log (a run of a fedrsu without the option)
# the per-client tables' reference: a run -> zero flow's ``<metric>_mean`` / ``_std`` over the clients of that run's
# per-client metrics (dashboards.evaluation_points.zero_flow_client_summary), or None where it cannot be scored
ClientReference = Callable[[TrialRecord], Optional[Mapping[str, float]]]
BOLD_NOTE = ("Bold: the best value per column (lowest epe3d, highest accs, accr and Imp.), Central Learning excluded "
             "(as in the paper)")


def _agreed(runs: list[TrialRecord], reference: ClientReference | None) -> Mapping[str, float] | None:
    """The one reference of ``runs`` (None when there is none, or when runs over other clients disagree)."""
    if reference is None or not runs:
        return None
    found = {tuple(sorted((k, round(v, 9)) for k, v in ref.items())) for r in runs if (ref := reference(r))}
    return dict(next(iter(found))) if len(found) == 1 else None


def _reference_cell(ref: Mapping[str, float] | None, key: str) -> Cell | None:
    return _cell([SCALE * ref[key]] if ref and key in ref else [])


def add_reference_row(table: Table, cells: list[Cell | None]) -> None:
    """The per-client zero-flow row (when any of its cells has a value), the one bold must beat."""
    if any(c is not None for c in cells):
        table.rows.append((CLIENT_REFERENCE_ROW, cells))
        table.reference = CLIENT_REFERENCE_ROW
    table.bold_skip = {n for n in table.labels() if n.startswith("Central Learning")}
    table.notes.append(BOLD_NOTE + (", and only where it beats the zero-flow row." if table.reference else "."))


def generalization_table(sweep: Sweep, reference: dict[str, float] | None = None) -> Table | None:
    """Paper Tables 2/3: the final global model on the seen and unseen clients' test data.

    ``reference`` (``seen/<metric>``, ``unseen/<metric>``, e.g. the zero-flow answer) adds a
    last row, repeated across participation columns and never highlighted."""
    runs = [r for r in sweep.runs if S.SEEN_EPE3D in r.metrics]
    if not runs:
        return None
    evals = [(S.SEEN, "On Seen Clients")]
    if any(S.UNSEEN_EPE3D in r.metrics for r in runs):
        evals.append((S.UNSEEN, "On Unseen Clients"))
    fracs = sorted({r.participation for r in runs}, reverse=True)
    partials = [f for f in fracs if f < 1]
    columns = [(title, _part_name(f, partials), label) for _, title in evals for f in fracs for _, label in METRICS]
    uploads = any(S.SUMMARY_BYTES_UP in r.metrics for r in runs)
    if uploads:
        columns += [(UPLOAD_GROUP, _part_name(f, partials), UPLOAD_LABEL) for f in fracs]
    label = Labeller(runs, hidden=("participation",))
    table = Table("generalization", "Generalization", f"{sweep.title}: final global model on the union of the seen clients' "
                  "test data and of the unseen (held-out) clients' test data, full and partial participation "
                  "(paper Tables 2 and 3).", columns, notes=[SEEDS_NOTE])
    repeated = False
    for name, group in group_runs(runs, label).items():
        by_frac = defaultdict(list)
        for r in group:
            by_frac[r.participation].append(r)
        cells = []
        for ev, _ in evals:
            for f in fracs:
                at, note = by_frac.get(f, []), ""
                if not at and participation_free(group[0].algorithm) and by_frac:
                    at, note = by_frac[max(by_frac)], "†"
                    repeated = True
                cells += [_metric(at, S.eval_metric(ev, m), note) for m, _ in METRICS]
        if uploads:
            cells += [uploaded_mb(by_frac.get(f, [])) for f in fracs]
        add_row(table, name, cells, group)
    if reference:
        table.rows.append((REFERENCE_ROW, [_cell([SCALE * reference[k]] if (k := S.eval_metric(ev, m)) in reference else [])
                                           for ev, _ in evals for _ in fracs for m, _ in METRICS]
                           + [None] * (len(fracs) if uploads else 0)))
        table.reference = REFERENCE_ROW
    table.bold_min = [j for j, c in enumerate(columns) if c[2].startswith("epe3d")]
    table.bold_max = [j for j, c in enumerate(columns) if c[2].startswith(("accs", "accr"))]
    table.bold_skip = {n for n in table.labels() if n.startswith("Central Learning")}
    if repeated:
        table.notes.append(REPEAT_NOTE)
    if uploads:
        table.notes.append(UPLOAD_NOTE)
    table.notes.append(BOLD_NOTE.replace(", accr and Imp.", " and accr")
                       + (", and only where it beats the zero-flow row." if reference else "."))
    return table


def uploaded_mb(runs: list[TrialRecord]) -> Cell | None:
    """Megabytes the run's clients uploaded in all (``summary/bytes_up``, 10^6 bytes), mean ± std over seeds; none
    for Central Learning, whose one pooled client is not an RSU's link (the raw points it pools are not counted)."""
    return _cell([r.metrics[S.SUMMARY_BYTES_UP] / 1e6 for r in runs
                  if S.SUMMARY_BYTES_UP in r.metrics and r.algorithm != "central"])


def axis_table(sweep: Sweep, param: str, key: str, title: str, reference: dict[str, float] | None = None,
               value_of: Callable[[TrialRecord], str] | None = None) -> Table | None:
    """A compact table over one grid axis (``param``: its config key as MLflow logs the param, e.g.
    ``fl.compression.upload``): per value and method, the final seen epe3d, the megabytes uploaded and, where the
    runs logged it, the simulated run time. None unless the runs hold two values of it. ``reference``: the
    zero-flow row (seen epe3d) that bold must beat. ``value_of``: a run's row value when more than the one param
    sets it (default: the param's value)."""
    runs = [r for r in sweep.runs if S.SEEN_EPE3D in r.metrics]
    value_of = value_of or (lambda r: r.params.get(param, NOT_SET))
    values = list(dict.fromkeys(value_of(r) for r in sorted(runs, key=lambda r: r.start_time)))
    if len(values) < 2:
        return None
    columns = [(METRICS[0][1].replace("epe3d", "seen epe3d"),), (UPLOAD_LABEL,)]
    timed = any(S.SUMMARY_SIM_TIME_S in r.metrics for r in runs)
    if timed:
        columns.append((SIM_TIME_LABEL,))
    table = Table(key, title, f"{sweep.title}: final global model on the seen clients' test data, the megabytes "
                  f"uploaded over the run{' and the simulated run time' if timed else ''}, per value of {param}.",
                  columns, row_header=f"{param} · method", notes=[SEEDS_NOTE, UPLOAD_NOTE])
    hidden = tuple(d for d, p in Labeller.DIM_PARAMS.items() if p == param)
    label = Labeller(runs, hidden=hidden + (("participation",) if len({r.participation for r in runs}) < 2 else ()))
    for value in values:
        at = [r for r in runs if value_of(r) == value]
        for name, group in group_runs(at, label).items():
            cells = [_metric(group, S.SEEN_EPE3D), uploaded_mb(group)]
            if timed:
                cells.append(_cell([r.metrics[S.SUMMARY_SIM_TIME_S] for r in group if S.SUMMARY_SIM_TIME_S in r.metrics]))
            add_row(table, f"{value} · {name}", cells, group)
    if reference and S.SEEN_EPE3D in reference:
        table.rows.append((REFERENCE_ROW, [_cell([SCALE * reference[S.SEEN_EPE3D]]), *([None] * (len(columns) - 1))]))
        table.reference = REFERENCE_ROW
    table.bold_min = [0]
    table.bold_skip = {n for n in table.labels() if " · Central Learning" in n}
    return table


def compression_table(sweep: Sweep, reference: dict[str, float] | None = None) -> Table | None:
    """Accuracy against upload: the grid's ``fl.compression.upload`` axis (codec specs such as ``none``, ``bf16``,
    ``topk:0.1+int8``), :func:`axis_table`."""
    return axis_table(sweep, S.PARAM_COMPRESSION_UPLOAD, "compression", "Upload compression", reference,
                      value_of=compression_value)


def local_baseline(run: TrialRecord, runs: list[TrialRecord]) -> TrialRecord | None:
    """The Local run the improved ratio compares ``run`` with: same seed, backbone, V, preset and
    clients; single-modal (M = 0) when there is one, else the same M."""
    same = [r for r in runs if r.algorithm == "local" and r.seed == run.seed and r.backbone == run.backbone
            and r.V == run.V and r.preset == run.preset and r.param_list(S.PARAM_CLIENTS) == run.param_list(S.PARAM_CLIENTS)]
    return next((r for r in same if r.M == 0), None) or next((r for r in same if r.M == run.M), None)


def personalization_table(sweep: Sweep, client_reference: ClientReference | None = None) -> Table | None:
    """Paper Tables 4/6: each client's own (personalised, where the method has one) model on its test split; the
    zero-flow row (``client_reference``) has a mean and a std, no Imp."""
    runs = [r for r in sweep.runs if r.clients()]
    if not runs:
        return None
    columns = [(label, stat) for _, label in METRICS for stat in ("Mean", "Std.", "Imp. (%) ↑")]
    table = Table("personalization", "Personalization", f"{sweep.title}: mean and standard deviation over clients of "
                  "each client's final metric on its own test split, and Imp., the share of clients better than in the "
                  "Local run of the same seed and setting (paper Tables 4 and 6).", columns, notes=[SEEDS_NOTE])
    for name, group in group_runs(runs, Labeller(runs)).items():
        summaries, ratios = [], []
        for r in group:
            base = None if r.algorithm == "local" else local_baseline(r, runs)
            if base is None:
                summaries.append(personalized_summary(r.clients()))
            else:
                s = improved_ratio(r.metrics, base.metrics)
                summaries.append(s)
                ratios.append(s)
        cells = []
        for m, _ in METRICS:
            cells.append(_cell([SCALE * s[f"{m}_mean"] for s in summaries if f"{m}_mean" in s]))
            cells.append(_cell([SCALE * s[f"{m}_std"] for s in summaries if f"{m}_std" in s]))
            cells.append(_cell([SCALE * s[f"{m}_improved_ratio"] for s in ratios if f"{m}_improved_ratio" in s]))
        add_row(table, name, cells, group)
    ref = _agreed(runs, client_reference)
    add_reference_row(table, [c for m, _ in METRICS for c in (_reference_cell(ref, f"{m}_mean"),
                                                              _reference_cell(ref, f"{m}_std"), None)])
    table.bold_min = [j for j, c in enumerate(columns) if c == (METRICS[0][1], "Mean")]
    table.bold_max = [j for j, c in enumerate(columns) if (c[1] == "Mean" and j not in table.bold_min) or c[1].startswith("Imp.")]
    return table


def _client_mean(r: TrialRecord, metric: str) -> float | None:
    if S.pfl_mean(metric) in r.metrics:
        return r.metrics[S.pfl_mean(metric)]
    s = personalized_summary(r.clients())
    return s.get(f"{metric}_mean")


def _pivot(sweep: Sweep, dim: str, values_of: Callable[[TrialRecord], int], key: str, title: str, caption: str,
           head: str, descending: bool, client_reference: ClientReference | None = None) -> Table | None:
    runs = [r for r in sweep.runs if r.clients()]
    values = sorted({values_of(r) for r in runs}, reverse=descending)
    if len(values) < 2:
        return None
    columns = [(f"{head}={v}",) for v in values]
    table = Table(key, title, f"{sweep.title}: {caption}", columns,
                  row_header=f"{'Multi-Modal +' if dim == 'M' else 'Vehicle clients'}", notes=[SEEDS_NOTE])
    for name, group in group_runs(runs, Labeller(runs, hidden=(dim,))).items():
        cells = []
        for v in values:
            at = [_client_mean(r, "epe3d") for r in group if values_of(r) == v]
            cells.append(_cell([SCALE * x for x in at if x is not None]))
        add_row(table, name, cells, group)
    add_reference_row(table, [_reference_cell(_agreed([r for r in runs if values_of(r) == v], client_reference),
                                              "epe3d_mean") for v in values])  # its own clients per column (V)
    table.bold_min = list(range(len(columns)))
    return table


def multimodal_table(sweep: Sweep, client_reference: ClientReference | None = None) -> Table | None:
    """Paper Table 5: epe3d (cm, mean over clients) against the number M of multi-modal clients."""
    return _pivot(sweep, "M", lambda r: r.M, "multimodal", "Multi-modal clients (M)",
                  "epe3d (cm, mean over clients of each client's final epe3d) against the number M of clients whose "
                  "Chamfer term is weighted by the static probability from optical flow (paper Table 5).", "M", True,
                  client_reference)


def vehicle_table(sweep: Sweep, client_reference: ClientReference | None = None) -> Table | None:
    """Paper Table 8: epe3d (cm, mean over RSU clients) against the number V of vehicle clients."""
    return _pivot(sweep, "V", lambda r: r.V, "vehicles", "Vehicle clients (V)",
                  "epe3d (cm, mean over the RSU clients of each client's final epe3d) against the number V of vehicle "
                  "clients joining training (paper Table 8).", "V", False, client_reference)


def backbone_table(sweep: Sweep, client_reference: ClientReference | None = None) -> Table | None:
    """Paper Table 7: the self-supervised backbones, per-client means of epe3d, accs, accr."""
    runs = [r for r in sweep.runs if r.clients()]
    if len({r.backbone for r in runs}) < 2:
        return None
    columns = [(label,) for _, label in METRICS]
    table = Table("backbones", "Self-supervised backbones", f"{sweep.title}: mean over clients of each client's final "
                  "metric per scene-flow backbone (paper Table 7).", columns, row_header="Base method + backbone",
                  notes=[SEEDS_NOTE])
    label = Labeller(runs, hidden=("backbone",))
    for name, group in group_runs(runs, lambda r: f"{label(r)} + {BACKBONES.get(r.backbone, r.backbone)}").items():
        add_row(table, name, [_cell([SCALE * v for r in group if (v := _client_mean(r, m)) is not None])
                              for m, _ in METRICS], group)
    ref = _agreed(runs, client_reference)
    add_reference_row(table, [_reference_cell(ref, f"{m}_mean") for m, _ in METRICS])
    table.bold_min, table.bold_max = [0], [1, 2]
    return table


TABLE_BUILDERS = (generalization_table, personalization_table, multimodal_table, backbone_table, vehicle_table)


def paper_tables(sweep: Sweep, reference: dict[str, float] | None = None,
                 client_reference: ClientReference | None = None) -> list[Table]:
    """Every paper table this sweep's runs can fill, in the paper's order (``reference``: see
    :func:`generalization_table`; ``client_reference``: the per-client tables' zero-flow row)."""
    tables = ([generalization_table(sweep, reference), compression_table(sweep, reference)]
              + [build(sweep, client_reference) for build in TABLE_BUILDERS[1:]])
    return [t for t in tables if t is not None]
