"""The paper's Fig. 7: one test pair, source points and each method's predicted points.

Black rings (larger than the predicted dots, drawn first): the source cloud pc1, so a prediction that
barely moves the points still shows the source around it. Predicted cloud pc1 + flow: blue where the point's end-point
error is below 0.3 m, red elsewhere (FedRSU paper Sec. V-G). The report's picture starts with two
reference panels, the ground truth (source + ground-truth flow) and zero flow (the source itself,
against the grey target pc2), then the methods as in the paper: Central, Federated (FedAvg), Local,
each the trial's final model logged by ``TrialRun.log_final`` (``model/global.npz``; Local: the
client's ``model/client/<id>.npz``). The pair is the test pair with the most moving points of the
first seen client with ground truth; its points are the ones the evaluation scored
(:mod:`dashboards.evaluation_points`).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from mlflow.tracking import MlflowClient

from fedrsu.common import params as P
from fedrsu.common import tracking_schema as S
from fedrsu.sceneflow.backbones import build_backbone
from fedrsu.config import ExperimentConfig
from fedrsu.catalog import client_info

from dashboards.evaluation_points import eval_pairs, eval_sample
from dashboards.figures import figure_legend, legend_below
from dashboards.paper_tables import Labeller
from dashboards.runs import Sweep, TrialRecord, run_config
from dashboards.store import load_model

EPE_OK = 0.3  # m: "correct" predicted point (paper Fig. 7)
PANEL_ORDER = ("central", "fedavg", "local")
DYNAMIC = 0.05  # m per frame


def _models(run: TrialRecord) -> list[str]:
    return run.models()


def pick_runs(sweep: Sweep, limit: int = 3) -> list[TrialRecord]:
    """Central, FedAvg, Local (full participation, lowest seed) when they logged models, else any."""
    with_models = sorted((r for r in sweep.runs if _models(r)), key=lambda r: (-r.participation, r.seed, r.M, r.V))
    chosen = [next(r for r in with_models if r.algorithm == a) for a in PANEL_ORDER if any(r.algorithm == a for r in with_models)]
    for r in with_models:
        if len(chosen) >= limit:
            break
        if r.algorithm not in {c.algorithm for c in chosen}:
            chosen.append(r)
    return chosen[:limit]


def load_params(client: MlflowClient, run: TrialRecord, name: str) -> P.Params:
    return load_model(client, run.run_id, name)


def figure_client(cfg: ExperimentConfig) -> str:
    ids = [c for c in cfg.data.clients if client_info(c).has_gt]
    if not ids:
        raise LookupError("no training client with ground truth to picture")
    return ids[0]


def figure_sample(cfg: ExperimentConfig, client_id: str) -> dict[str, np.ndarray]:
    """The test pair with the most moving points, with the points the evaluation scored."""
    pairs = eval_pairs(cfg, client_id)
    if not pairs:
        raise LookupError(f"client {client_id} has no test pairs")
    i = int(np.argmax([(np.linalg.norm(p.flow, axis=1) > DYNAMIC).sum() for p in pairs]))
    return eval_sample(cfg, client_id, i, pairs[i]) | {"pair_id": pairs[i].pair_id}


@torch.no_grad()
def predict(cfg: ExperimentConfig, params: P.Params, sample: dict[str, np.ndarray]) -> np.ndarray:
    model = build_backbone(cfg.model.backbone, cfg.model.preset, **cfg.model.options)
    P.set_params(model, params)
    model.eval()
    pc1, pc2 = (torch.from_numpy(sample[k][None]) for k in ("pc1", "pc2"))
    return model(pc1, pc2)[-1][0].numpy()


def draw_flow_panel(ax, pc1: np.ndarray, pred: np.ndarray, gt: np.ndarray | None, title: str,
                    pc2: np.ndarray | None = None) -> dict[str, float]:
    """One Fig. 7 panel (bird's-eye view), bottom to top: the target ``pc2`` in grey (when given), the
    source ``pc1`` as black rings (larger than the predicted dots, so it stays visible around a prediction
    that hardly moves it), then ``pc1 + pred``: blue where its end-point error against ``gt`` is below
    :data:`EPE_OK`, red elsewhere (all blue without ``gt``). Returns ``{"epe3d", "correct"}`` (empty without ``gt``)."""
    warped = pc1 + pred
    if pc2 is not None:
        ax.scatter(pc2[:, 0], pc2[:, 1], s=6, c="0.6", alpha=0.5, linewidths=0, zorder=1, label="target pc2")
    ax.scatter(pc1[:, 0], pc1[:, 1], s=28, facecolors="none", edgecolors="black", linewidths=0.7, alpha=0.7, zorder=2,
               label="source pc1 (rings)")
    summary: dict[str, float] = {}
    if gt is None:
        ax.scatter(warped[:, 0], warped[:, 1], s=5, c="blue", alpha=0.85, linewidths=0, zorder=3, label="source + predicted flow")
        ax.set_title(title, fontsize=9)
    else:
        epe = np.linalg.norm(pred - gt, axis=1)
        ok = epe < EPE_OK
        ax.scatter(warped[ok, 0], warped[ok, 1], s=5, c="blue", alpha=0.85, linewidths=0, zorder=3, label=f"source + flow, epe3d < {EPE_OK} m")
        ax.scatter(warped[~ok, 0], warped[~ok, 1], s=5, c="red", alpha=0.85, linewidths=0, zorder=3, label=f"source + flow, epe3d >= {EPE_OK} m")
        ax.set_title(f"{title}\nepe3d {100 * epe.mean():.1f} cm, {100 * ok.mean():.0f}% < {EPE_OK} m", fontsize=9)
        summary = {"epe3d": float(epe.mean()), "correct": float(ok.mean())}
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    return summary


def pair_figure(path: str | Path, pc1: np.ndarray, pc2: np.ndarray, preds: list[tuple[str, np.ndarray]],
                gt: np.ndarray | None, title: str) -> Path:
    """Fig. 7 of one pair: a :func:`draw_flow_panel` per ``(label, predicted flow)`` of ``preds``."""
    fig = Figure(figsize=(5.0 * len(preds), 5.0))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(preds), squeeze=False)[0]
    for ax, (label, pred) in zip(axes, preds):
        draw_flow_panel(ax, pc1, pred, gt, label, pc2=pc2 if gt is None else None)
    fig.suptitle(title, fontsize=10)
    legend_below(fig, figure_legend(fig, axes))
    fig.savefig(path, dpi=100)
    return Path(path)


GROUND_TRUTH, ZERO_FLOW = "Ground truth (source + gt flow)", "Zero flow (f = 0: the source itself)"


def flow_figure(tracking_uri: str, sweep: Sweep, path: Path) -> tuple[Path, list[dict]] | None:
    """Write the figure; returns it with one summary per panel (method, epe3d, share correct), the
    ground-truth and zero-flow panels first."""
    runs = pick_runs(sweep)
    if not runs:
        return None
    client = MlflowClient(tracking_uri)
    label = Labeller(sweep.runs)
    cfg0 = run_config(client, runs[0])
    cid = figure_client(cfg0)
    sample = figure_sample(cfg0, cid)
    pc1, pc2, gt = sample["pc1"], sample["pc2"], sample["flow"]
    fig = Figure(figsize=(4.6 * (len(runs) + 2), 4.8))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(runs) + 2, squeeze=False)[0]
    panels = [{"method": GROUND_TRUTH, **draw_flow_panel(axes[0], pc1, gt, gt, GROUND_TRUTH)},
              {"method": ZERO_FLOW, **draw_flow_panel(axes[1], pc1, np.zeros_like(gt), gt, ZERO_FLOW, pc2=pc2)}]
    for ax, run in zip(axes[2:], runs):
        cfg = run_config(client, run)
        name = S.GLOBAL_MODEL if S.GLOBAL_MODEL in _models(run) else S.client_model(cid)
        if name not in _models(run):
            ax.set_title(f"{label(run)}: no model of {cid}")
            continue
        pred = predict(cfg, load_params(client, run, name), sample)
        summary = draw_flow_panel(ax, pc1, pred, gt, label(run))
        panels.append({"method": label(run), "run_id": run.run_id, "model": name, **summary})
    fig.suptitle(f"{sweep.title}: test pair {sample['pair_id']} of {cid} ({cfg0.data.num_points} points, bird's-eye view)")
    legend_below(fig, figure_legend(fig, axes, ncol=4))
    fig.savefig(path, dpi=100)
    return path, panels
