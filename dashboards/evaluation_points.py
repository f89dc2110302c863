"""The evaluation's test points, re-drawn outside a run, and the zero-flow reference on them.

``RSUClient.evaluate`` samples each test pair's points once from a seed of (data seed,
client, pair index), capped at ``eval.max_pairs`` pairs; :func:`eval_sample` draws the same
points, so a report's picture or reference row is scored on exactly what the runs were.
The zero-flow reference (f = 0, :class:`fedrsu.sceneflow.baselines.ZeroFlow`) is the "everything is
static" answer: its epe3d is the mean true motion, the bar a learnt model must clear.
"""
from __future__ import annotations

import numpy as np

from fedrsu.catalog import client_info
from fedrsu.common import tracking_schema as S
from fedrsu.config import ExperimentConfig
from fedrsu.data.pairs import ScenePair
from fedrsu.data.training.batching import sample_pair
from fedrsu.data.training.sources import load_client_data
from fedrsu.fl.metric_sums import MetricSums, personalized_summary
from fedrsu.sceneflow.metrics import pair_metrics
from fedrsu.common.seeding import stable_seed


def eval_pairs(cfg: ExperimentConfig, client_id: str) -> list[ScenePair]:
    pairs = load_client_data(cfg.data, client_id, need_train=False).test
    return pairs if cfg.eval.max_pairs is None else pairs[: cfg.eval.max_pairs]


def eval_sample(cfg: ExperimentConfig, client_id: str, index: int, pair: ScenePair) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(stable_seed("eval", cfg.data.seed, client_id, index))
    return sample_pair(pair, cfg.data.num_points, rng)


def zero_flow_metrics(cfg: ExperimentConfig, client_ids: list[str] | tuple[str, ...]) -> dict[str, float]:
    """Union metrics of f = 0 over the test pairs of ``client_ids`` (the clients with ground truth)."""
    sums = MetricSums()
    for cid in client_ids:
        if not client_info(cid).has_gt:
            continue
        for i, pair in enumerate(eval_pairs(cfg, cid)):
            flow = eval_sample(cfg, cid, i, pair)["flow"]
            sums.add(pair_metrics(np.zeros_like(flow), flow))
    return sums.means()


def zero_flow_reference(cfg: ExperimentConfig) -> dict[str, float]:
    """``{"seen/<metric>": ..., "unseen/<metric>": ...}`` of f = 0, as the runs of ``cfg`` log them."""
    out = {S.eval_metric(S.SEEN, k): v for k, v in zero_flow_metrics(cfg, cfg.data.clients).items()}
    if cfg.data.unseen_clients:
        out.update({S.eval_metric(S.UNSEEN, k): v for k, v in zero_flow_metrics(cfg, cfg.data.unseen_clients).items()})
    return out


def zero_flow_client_summary(cfg: ExperimentConfig, client_ids: list[str] | tuple[str, ...]) -> dict[str, float]:
    """f = 0 as the per-client tables summarise a method: ``<metric>_mean`` / ``_std`` over ``client_ids`` (those
    with ground truth) of each client's own zero-flow metric on its test points."""
    per_client = {cid: zero_flow_metrics(cfg, [cid]) for cid in client_ids if client_info(cid).has_gt}
    return personalized_summary({cid: m for cid, m in per_client.items() if m})
