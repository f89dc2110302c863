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
        if cfg.data.population is not None:  # virtual RSUs: nothing is read until a pair is needed
            train_pairs: Sequence[ScenePair] = chain_pairs(
                [population_pairs(cfg.data, s, "train", s in spec.multimodal_sources) for s in spec.train_sources])
            self.test_pairs: Sequence[ScenePair] = population_pairs(cfg.data, spec.eval_source, "test") if spec.eval_source else []
        else:
            train_pairs = []
            for source in spec.train_sources:
                data = load_client_data(cfg.data, source)
                for pair in data.train:
                    if source not in spec.multimodal_sources:
                        pair.static_prob = pair.static_valid = None
                    train_pairs.append(pair)
            self.test_pairs = load_client_data(cfg.data, spec.eval_source, need_train=False).test if spec.eval_source else []
        self.train_pairs = train_pairs
        if cfg.eval.max_pairs is not None:
            self.test_pairs = self.test_pairs[: cfg.eval.max_pairs]
        self.device = resolve_device(cfg.runtime.device)
        task = SceneFlowTask(train_pairs, cfg.data.num_points, cfg.loss, self.device) if train_pairs else None
        super().__init__(spec.client_id, model if model is not None else build_model(cfg).to(self.device), task,
                         algorithm or build_algorithm(cfg.fl.algorithm, cfg.fl.hparams), cfg.train, cfg.seed)

    @torch.no_grad()
    def evaluate(self, params: P.Params | None, personal: bool = False) -> EvalResult:
        """Metrics of the global (or personalised) model on this client's test split.

        Test points are sampled once per pair from a seed of (data seed, client, pair),
        so every round, algorithm and backbone is scored on the same points.
        """
        sums, zero = MetricSums(), MetricSums()
        if not self.test_pairs:
            return EvalResult(self.client_id, sums, zero)
        with torch.enable_grad():  # fine-tuning (FedAvg+FT) trains before evaluation
            module = self.eval_module(params, personal)
        module.eval()
        n = self.cfg.data.num_points
        bs = self.cfg.eval.batch_size
        for start in range(0, len(self.test_pairs), bs):
            samples = []
            for i in range(start, min(start + bs, len(self.test_pairs))):
                rng = np.random.default_rng(stable_seed("eval", self.cfg.data.seed, self.spec.eval_source, i))
                samples.append(sample_pair(self.test_pairs[i], n, rng, self.cfg.eval.tracked_share))
            batch = collate(samples)
            on_device = batch.to(self.device)
            with autocast(self.device, self.cfg.train.precision):
                pred = module(on_device.pc1, on_device.pc2)[-1]
            pred = pred.float().cpu().numpy()  # to the host only for the metrics
            for b in range(batch.size):
                gt = batch.flow[b].numpy()
                sums.add(pair_metrics(pred[b], gt))
                zero.add(pair_metrics(np.zeros_like(gt), gt))
        return EvalResult(self.client_id, sums, zero)
