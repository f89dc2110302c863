"""The pure RSU client: holds its shard(s), its model and its personal state.

A Ray actor (``actors.client_actor``) wraps exactly this class; the in-process executor
uses it directly. Only weights and numbers leave it (``ClientUpdate``, ``EvalResult``).
"""
from __future__ import annotations

import copy
import time
from typing import Any, Callable, Mapping

import numpy as np
import torch

from fedrsu import params as P
from fedrsu.algorithm import Algorithm, ClientContext, build_algorithm
from fedrsu.backbones import build_backbone
from fedrsu.config import ExperimentConfig
from fedrsu.data.batching import collate, sample_pair
from fedrsu.data.pairs import ScenePair
from fedrsu.data.sources import load_client_data
from fedrsu.data.synthetic import stable_seed
from fedrsu.execution import ClientUpdate, EvalResult
from fedrsu.local import train_local
from fedrsu.metrics import MetricSums, pair_metrics
from fedrsu.plan import ClientSpec


def build_model(cfg: ExperimentConfig) -> torch.nn.Module:
    return build_backbone(cfg.model.backbone, cfg.model.preset, **cfg.model.options)


def initial_params(cfg: ExperimentConfig) -> P.Params:
    """The global model's initial weights: a function of the experiment seed only."""
    torch.manual_seed(stable_seed("init", cfg.seed) % (2**63))
    return P.get_params(build_model(cfg))


def _seed_everything(*parts: object) -> np.random.Generator:
    seed = stable_seed(*parts)
    torch.manual_seed(seed % (2**63))
    return np.random.default_rng(seed)


class RSUClient:
    def __init__(self, spec: ClientSpec, cfg: ExperimentConfig, algorithm: Algorithm | None = None):
        self.spec = spec
        self.cfg = cfg
        self.algorithm = algorithm or build_algorithm(cfg.fl.algorithm, cfg.fl.hparams)
        if cfg.runtime.torch_threads:
            torch.set_num_threads(cfg.runtime.torch_threads)
        self.train_pairs: list[ScenePair] = []
        for source in spec.train_sources:
            data = load_client_data(cfg.data, source)
            for pair in data.train:
                if source not in spec.multimodal_sources:
                    pair.static_prob = pair.static_valid = None
                self.train_pairs.append(pair)
        self.test_pairs: list[ScenePair] = load_client_data(cfg.data, spec.eval_source, need_train=False).test if spec.eval_source else []
        if cfg.eval.max_pairs is not None:
            self.test_pairs = self.test_pairs[: cfg.eval.max_pairs]
        self.model = build_model(cfg)
        self._personal_module: torch.nn.Module | None = None
        self.state: dict[str, Any] = {}
        self.last_global: P.Params | None = None

    # ------------------------------------------------------------------ training
    @property
    def num_train(self) -> int:
        return len(self.train_pairs)

    def _personal(self) -> torch.nn.Module:
        if self._personal_module is None:
            self._personal_module = copy.deepcopy(self.model)
            if "personal" in self.state:
                P.set_params(self._personal_module, self.state["personal"])
        return self._personal_module

    def fit(
        self,
        round_idx: int,
        params: P.Params | None,
        extras: Mapping[str, P.Params],
        max_steps: int | None = None,
        should_stop: Callable[[], bool] | None = None,
    ) -> ClientUpdate:
        """One round of local work: load the round's weights, run every phase, upload."""
        t0 = time.perf_counter()
        rng = _seed_everything("fit", self.cfg.seed, self.spec.client_id, round_idx)
        if params is not None:
            P.set_params(self.model, params)
            self.last_global = params
            if "personal" not in self.state and any(ph.model == "personal" for ph in self.algorithm.phases):
                self.state["personal"] = {k: np.array(v) for k, v in params.items()}
        ctx = ClientContext(self.spec.client_id, round_idx, self.model, params or {}, extras, self.state,
                            num_samples=self.num_train)
        totals = {"steps": 0, "loss": [], "chamfer": [], "smoothness": []}
        for phase in self.algorithm.phases:
            module = self.model if phase.model == "global" else self._personal()
            ctx.model = module
            for hook in phase.hooks:
                hook.on_round_start(ctx)
            budget = None if max_steps is None else max(0, max_steps - totals["steps"])
            if budget == 0:
                break
            res = train_local(
                module, self.train_pairs, ctx=ctx, hooks=phase.hooks, train_cfg=self.cfg.train, loss_cfg=self.cfg.loss,
                n_points=self.cfg.data.num_points, rng=rng, epochs=phase.epochs or self.cfg.train.local_epochs,
                trainable=phase.trainable, max_steps=budget, should_stop=should_stop,
            )
            totals["steps"] += res.steps
            totals["loss"].append(res.loss)
            totals["chamfer"].append(res.chamfer)
            totals["smoothness"].append(res.smoothness)
            if phase.model == "personal":
                self.state["personal"] = P.get_params(module)
        for phase in self.algorithm.phases:
            ctx.model = self.model if phase.model == "global" else self._personal()
            for hook in phase.hooks:
                hook.on_round_end(ctx)
        upload = None
        if self.algorithm.upload == "global":
            upload = {k: v for k, v in P.get_params(self.model).items() if k not in ctx.exclude_keys}
        return ClientUpdate(
            client_id=self.spec.client_id, params=upload, num_samples=self.num_train, steps=totals["steps"],
            loss=float(np.mean(totals["loss"])) if totals["loss"] else float("nan"),
            chamfer=float(np.mean(totals["chamfer"])) if totals["chamfer"] else float("nan"),
            smoothness=float(np.mean(totals["smoothness"])) if totals["smoothness"] else float("nan"),
            extras=dict(ctx.extras), train_time_s=time.perf_counter() - t0,
        )

    # ------------------------------------------------------------------ evaluation
    def _eval_module(self, params: P.Params | None, personal: bool) -> torch.nn.Module:
        module = copy.deepcopy(self.model)
        if personal and self.algorithm.eval_model == "personal" and "personal" in self.state:
            P.set_params(module, self.state["personal"])
        elif params is not None:
            P.set_params(module, params)
        if personal:
            ctx = ClientContext(self.spec.client_id, -1, module, params or self.last_global or {}, {}, self.state,
                                num_samples=self.num_train)
            for hook in self.algorithm.client_hooks:
                hook.personalize(ctx)
            module = ctx.model
        return module

    @torch.no_grad()
    def evaluate(self, params: P.Params | None, personal: bool = False) -> EvalResult:
        """Metrics of the global (or personalised) model on this client's test split.

        Test points are sampled once per pair from a seed of (data seed, client, pair),
        so every round, algorithm and backbone is scored on the same points.
        """
        sums = MetricSums()
        if not self.test_pairs:
            return EvalResult(self.spec.client_id, sums)
        module = self._eval_module(params, personal)
        module.eval()
        n = self.cfg.data.num_points
        bs = self.cfg.eval.batch_size
        for start in range(0, len(self.test_pairs), bs):
            samples = []
            for i in range(start, min(start + bs, len(self.test_pairs))):
                rng = np.random.default_rng(stable_seed("eval", self.cfg.data.seed, self.spec.eval_source, i))
                samples.append(sample_pair(self.test_pairs[i], n, rng))
            batch = collate(samples)
            pred = module(batch.pc1, batch.pc2)[-1].numpy()
            for b in range(batch.size):
                sums.add(pair_metrics(pred[b], batch.flow[b].numpy()))
        return EvalResult(self.spec.client_id, sums)

    def personal_params(self) -> P.Params | None:
        return self.state.get("personal")

    # ------------------------------------------------------------------ checkpoints
    def get_state(self) -> dict[str, Any]:
        return {"state": copy.deepcopy(self.state), "last_global": self.last_global}

    def set_state(self, st: Mapping[str, Any]) -> None:
        self.state = copy.deepcopy(dict(st["state"]))
        self.last_global = st.get("last_global")
        self._personal_module = None
