"""The RSU client: its shard(s) as a scene-flow task, its test split, a backbone.

A Ray actor (``actors.client_actor``) wraps exactly :class:`RSUClient`; the in-process
executor (:mod:`fedrsu.runs.in_process`) uses it directly. A client of a population
(``data.population``) is cheap to construct: its pairs are sequences that generate and map its
shard on first access (:mod:`fedrsu.data.training.population`), so a host may construct every
configured client up front and pay data only for those that train or evaluate.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from fedrsu.common import params as P
from fedrsu.fl.algorithm import Algorithm
from fedrsu.fl.algorithms import build_algorithm
from fedrsu.config import ExperimentConfig
from fedrsu.data.pairs import ScenePair
from fedrsu.data.training.batching import collate, sample_pair
from fedrsu.data.training.population import chain_pairs, population_pairs
from fedrsu.data.training.sources import load_client_data
from fedrsu.data.training.validation import split_validation
from fedrsu.sceneflow.losses import self_supervised_loss
from fedrsu.common.device import resolve_device
from fedrsu.fl.client import FLClient
from fedrsu.fl.metric_sums import MetricSums
from fedrsu.sceneflow.metrics import pair_metrics
from fedrsu.sceneflow.model import build_model
from fedrsu.fl.plan import ClientSpec
from fedrsu.common.precision import autocast
from fedrsu.rsu.task import SceneFlowTask
from fedrsu.common.seeding import stable_seed
from fedrsu.fl.wire import EvalResult


class RSUClient(FLClient):
    """An RSU: its shard(s) as a scene-flow task, its test split, a backbone.

    ``model``: the module to train in, shared by the clients one process hosts (every call loads
    the weights it trains from first, so no client's weights live in it between calls); a new
    backbone when not given."""

    def __init__(self, spec: ClientSpec, cfg: ExperimentConfig, algorithm: Algorithm | None = None,
                 model: torch.nn.Module | None = None):
        if cfg.runtime.torch_threads:
            torch.set_num_threads(cfg.runtime.torch_threads)
        self.spec = spec
        self.cfg = cfg
        share, dseed = cfg.data.val_share, cfg.data.seed
        sources: dict[str, Sequence[ScenePair]] = {}  # each source's training pairs, its validation split held out
        val: Sequence[ScenePair] = []
        for source in dict.fromkeys([*spec.train_sources, *([spec.val_source] if spec.val_source else [])]):
            trains, held = split_validation(self._training_pairs(source, source in spec.multimodal_sources), share, dseed, source)
            sources[source] = trains
            if source == spec.val_source:
                val = held
        if cfg.data.population is not None:  # virtual RSUs: nothing is read until a pair is needed
            train_pairs: Sequence[ScenePair] = chain_pairs([sources[s] for s in spec.train_sources])
            self.test_pairs: Sequence[ScenePair] = population_pairs(cfg.data, spec.eval_source, "test") if spec.eval_source else []
        else:
            train_pairs = [p for s in spec.train_sources for p in sources[s]]
            self.test_pairs = load_client_data(cfg.data, spec.eval_source, need_train=False).test if spec.eval_source else []
        self.train_pairs = train_pairs
        self.val_pairs = val
        if cfg.eval.max_pairs is not None:
            self.test_pairs = self.test_pairs[: cfg.eval.max_pairs]
        self.device = resolve_device(cfg.runtime.device)
        task = SceneFlowTask(train_pairs, cfg.data.num_points, cfg.loss, self.device) if train_pairs else None
        super().__init__(spec.client_id, model if model is not None else build_model(cfg).to(self.device), task,
                         algorithm or build_algorithm(cfg.fl.algorithm, cfg.fl.hparams), cfg.train, cfg.seed,
                         cfg.fl.compression)

    def _training_pairs(self, source: str, keep_static: bool) -> Sequence[ScenePair]:
        """``source``'s training pairs (its static probability dropped unless it trains multi-modally)."""
        if self.cfg.data.population is not None:
            return population_pairs(self.cfg.data, source, "train", keep_static)
        pairs = load_client_data(self.cfg.data, source).train
        if not keep_static:
            for pair in pairs:
                pair.static_prob = pair.static_valid = None
        return pairs

    @torch.no_grad()
    def evaluate(self, params: P.Params | None, personal: bool = False, split: str = "test") -> EvalResult:
        """Metrics of the global (or personalised) model on this client's test split, or (``split="val"``) on
        its validation split (``data.val_share`` of its training pairs): there the self-supervised loss
        (``loss``, ``chamfer``, ``smoothness``) too, and the flow metrics where its pairs have ground truth.

        Points are sampled once per pair from a seed of (data seed, client, pair), so every round, algorithm and
        backbone is scored on the same points.
        """
        pairs, source = (self.test_pairs, self.spec.eval_source) if split == "test" else (self.val_pairs, self.spec.val_source)
        sums, zero = MetricSums(), MetricSums()
        if not pairs:
            return EvalResult(self.client_id, sums, zero)
        with torch.enable_grad():  # fine-tuning (FedAvg+FT) trains before evaluation
            module = self.eval_module(params, personal)
        module.eval()
        n, bs = self.cfg.data.num_points, self.cfg.eval.batch_size
        for start in range(0, len(pairs), bs):
            samples = []
            for i in range(start, min(start + bs, len(pairs))):
                rng = np.random.default_rng(stable_seed("eval" if split == "test" else "val", self.cfg.data.seed, source, i))
                samples.append(sample_pair(pairs[i], n, rng, self.cfg.eval.tracked_share if split == "test" else 0.0))
            batch = collate(samples)
            on_device = batch.to(self.device)
            with autocast(self.device, self.cfg.train.precision):
                flows = module(on_device.pc1, on_device.pc2)
            pred = flows[-1].float().cpu().numpy()  # to the host only for the metrics
            losses = self._val_loss(on_device, flows) if split == "val" else {}
            for b in range(batch.size):
                if batch.flow is not None:
                    gt = batch.flow[b].numpy()
                    sums.add({**pair_metrics(pred[b], gt), **losses})
                    zero.add(pair_metrics(np.zeros_like(gt), gt))
                else:
                    sums.add(losses)
        return EvalResult(self.client_id, sums, zero)

    def _val_loss(self, batch, flows) -> dict[str, float]:
        """The self-supervised loss of ``flows`` on ``batch`` (what training minimises; needs no ground truth)."""
        with torch.autocast(device_type=batch.pc1.device.type, enabled=False):
            loss, parts = self_supervised_loss(batch.pc1, batch.pc2, [f.float() for f in flows], self.cfg.loss,
                                               batch.static_prob)
        return {"loss": float(loss), **{k: float(v) for k, v in parts.items()}}
