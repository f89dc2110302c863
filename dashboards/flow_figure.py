"""The paper's Fig. 7: one test pair, source points and each method's predicted points.

Black: the source cloud pc1. Predicted cloud pc1 + flow: blue where the point's end-point
error is below 0.3 m, red elsewhere (FedRSU paper Sec. V-G). Panels follow the paper:
Central, Federated (FedAvg), Local, each the trial's final model logged by
``TrialRun.log_final`` (``model/global.npz``; Local: the client's ``model/client/<id>.npz``).
The pair is the test pair with the most moving points of the first seen client with ground
truth; its points are the ones the evaluation scored (:mod:`dashboards.evaluation_points`).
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
    """One Fig. 7 panel (bird's-eye view): source ``pc1`` black, ``pc1 + pred`` blue where its
    end-point error against ``gt`` is below :data:`EPE_OK`, red elsewhere. Without ``gt`` the
    predicted points are all blue and ``pc2`` (when given) is drawn in grey as the target.
    Returns ``{"epe3d", "correct"}`` (empty without ``gt``)."""
    warped = pc1 + pred
    if gt is None and pc2 is not None:
        ax.scatter(pc2[:, 0], pc2[:, 1], s=2, c="0.7", label="target pc2")
    ax.scatter(pc1[:, 0], pc1[:, 1], s=2, c="black", label="source")
    summary: dict[str, float] = {}
    if gt is None:
        ax.scatter(warped[:, 0], warped[:, 1], s=3, c="blue", label="source + predicted flow")
        ax.set_title(title, fontsize=9)
    else:
        epe = np.linalg.norm(pred - gt, axis=1)
        ok = epe < EPE_OK
        ax.scatter(warped[ok, 0], warped[ok, 1], s=3, c="blue", label=f"epe3d < {EPE_OK} m")
        ax.scatter(warped[~ok, 0], warped[~ok, 1], s=3, c="red", label=f"epe3d >= {EPE_OK} m")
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
        draw_flow_panel(ax, pc1, pred, gt, label, pc2=pc2)
    axes[0].legend(fontsize=7, loc="upper right", markerscale=3)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    return Path(path)


def flow_figure(tracking_uri: str, sweep: Sweep, path: Path) -> tuple[Path, list[dict]] | None:
    """Write the figure; returns it with one summary per panel (method, epe3d, share correct)."""
    runs = pick_runs(sweep)
    if not runs:
        return None
    client = MlflowClient(tracking_uri)
    label = Labeller(sweep.runs)
    cfg0 = run_config(client, runs[0])
    cid = figure_client(cfg0)
    sample = figure_sample(cfg0, cid)
    fig = Figure(figsize=(5.0 * len(runs), 5.0))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(runs), squeeze=False)[0]
    panels = []
    for ax, run in zip(axes, runs):
        cfg = run_config(client, run)
        name = S.GLOBAL_MODEL if S.GLOBAL_MODEL in _models(run) else S.client_model(cid)
        if name not in _models(run):
            ax.set_title(f"{label(run)}: no model of {cid}")
            continue
        pred = predict(cfg, load_params(client, run, name), sample)
        summary = draw_flow_panel(ax, sample["pc1"], pred, sample["flow"], label(run))
        panels.append({"method": label(run), "run_id": run.run_id, "model": name, **summary})
    axes[0].legend(fontsize=7, loc="upper right", markerscale=3)
    fig.suptitle(f"{sweep.title}: test pair {sample['pair_id']} of {cid} ({cfg0.data.num_points} points, bird's-eye view)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    return path, panels
