"""The generic FL client: a model, a local task, an algorithm's phases and personal state.

``FLClient`` runs an algorithm's client phases (:class:`fedrsu.fl.algorithm.ClientPhase`)
through the one local loop (:func:`fedrsu.fl.local.train_local`) on any ``LocalTask`` and
keeps the state its hooks persist (Ditto's personal model, SCAFFOLD's c_i, FedPer's head).
It knows nothing about scene flow: the RSU client (:mod:`fedrsu.rsu.client`) gives it a
backbone and the self-supervised scene-flow task, the known-answer problems of
:mod:`fedrsu.fl.quadratic` a quadratic model and task. Only weights and numbers leave a
client (:class:`fedrsu.fl.wire.ClientUpdate`).
"""
from __future__ import annotations

import copy
import time
from typing import Any, Callable, Mapping

import numpy as np
import torch

from fedrsu.common import params as P
from fedrsu.fl.algorithm import Algorithm, ClientContext, ClientPhase
from fedrsu.config import TrainConfig
from fedrsu.config.compression import CompressionConfig
from fedrsu.fl.compression.transport import UploadEncoder, check_compression
from fedrsu.fl.execution import CLIENT_CALLS
from fedrsu.fl.local import LocalTask, planned_steps, train_local
from fedrsu.fl.protocol import ClientSession, ProtocolRequest
from fedrsu.common.seeding import stable_seed
from fedrsu.fl.wire import ClientUpdate


def phase_rng(*parts: object) -> np.random.Generator:
    """One stream per (run seed, client, round, phase): Ditto's personal phase draws the
    same batches as Local's only phase, so ditto(lambda=0)'s personal model is Local's."""
    seed = stable_seed(*parts)
    torch.manual_seed(seed % (2**63))
    return np.random.default_rng(seed)


class FLClient:
    """One client of an FL algorithm: a model, a local task and persistent personal state."""

    def __init__(self, client_id: str, model: torch.nn.Module, task: LocalTask | None, algorithm: Algorithm,
                 train_cfg: TrainConfig, seed: int = 0, compression: CompressionConfig | None = None):
        self.client_id = client_id
        self.model = model
        self.task = task
        self.algorithm = algorithm
        self.train_cfg = train_cfg
        self.seed = seed
        self._personal_module: torch.nn.Module | None = None
        self.state: dict[str, Any] = {}
        self.last_global: P.Params | None = None
        self._session: ClientSession | None = None  # this round's protocol session (fl.privacy; never checkpointed)
        codecs = None if compression is None else check_compression(compression, algorithm)
        self.encoder = None if codecs is None else UploadEncoder(codecs, seed, client_id)  # fl.compression

    # ------------------------------------------------------------------ training
    @property
    def num_train(self) -> int:
        return 0 if self.task is None else self.task.num_samples

    def _epochs(self, phase: ClientPhase) -> float:
        return phase.epochs or self.train_cfg.local_epochs

    def planned_steps(self) -> int:
        """Mini-batches of one full round of local work (all phases): the straggler clock's input."""
        if not self.num_train:
            return 0
        bpe = self.task.batches_per_epoch(self.train_cfg.batch_size)
        return sum(planned_steps(bpe, self._epochs(ph), self.train_cfg) for ph in self.algorithm.phases)

    def _personal(self) -> torch.nn.Module:
        if self._personal_module is None:
            self._personal_module = copy.deepcopy(self.model)
            if "personal" in self.state:
                P.set_params(self._personal_module, self.state["personal"])
        return self._personal_module

    def _context(self, round_idx: int, module: torch.nn.Module, params: P.Params | None,
                 extras: Mapping[str, P.Params]) -> ClientContext:
        return ClientContext(self.client_id, round_idx, module, params or self.last_global or {}, extras, self.state,
                             num_samples=self.num_train)

    def fit(
        self,
        round_idx: int,
        params: P.Params | None,
        extras: Mapping[str, P.Params],
        max_steps: int | None = None,
        should_stop: Callable[[], bool] | None = None,
    ) -> ClientUpdate:
        """One round of local work: load the round's weights, run every phase, upload.

        ``max_steps`` caps the mini-batches of the whole round (a straggler's partial work).
        """
        t0 = time.perf_counter()
        if self.encoder is not None:
            params = self.encoder.received(params)
        if params is None and "personal" not in self.state:
            raise RuntimeError(f"client {self.client_id}: round {round_idx} sent no weights (the server counts it as "
                               "holding its own model), but it holds none: its state was lost")
        if params is not None:
            P.set_params(self.model, params)
            self.last_global = params
            if "personal" not in self.state and any(ph.model == "personal" for ph in self.algorithm.phases):
                self.state["personal"] = {k: np.array(v) for k, v in params.items()}
                self._personal_module = None
        ctx = self._context(round_idx, self.model, params, extras)
        done, losses, parts = 0, [], {}
        for phase in self.algorithm.phases:
            module = self.model if phase.model == "global" else self._personal()
            ctx.model = module
            budget = None if max_steps is None else max_steps - done
            if budget is not None and budget <= 0:
                break
            for hook in phase.hooks:
                hook.on_round_start(ctx)
            rng = phase_rng("fit", self.seed, self.client_id, round_idx, phase.model, phase.trainable)
            res = train_local(module, self.task, ctx=ctx, hooks=phase.hooks, train_cfg=self.train_cfg, rng=rng,
                              epochs=self._epochs(phase), trainable=phase.trainable, inner_steps=phase.inner_steps,
                              max_steps=budget, should_stop=should_stop)
            done += res.steps
            losses.append(res.loss)
            for k, v in res.parts.items():
                parts.setdefault(k, []).append(v)
            if phase.model == "personal":
                self.state["personal"] = P.get_params(module)
        for phase in self.algorithm.phases:
            ctx.model = self.model if phase.model == "global" else self._personal()
            for hook in phase.hooks:
                hook.on_round_end(ctx)
        upload, extras = None, dict(ctx.extras)
        if self.algorithm.upload == "global":
            source = ctx.upload if ctx.upload is not None else P.get_params(self.model)
            upload = {k: v for k, v in source.items() if k not in ctx.exclude_keys}
            received = params or self.last_global or {}
            if self._session is not None:  # the round protocol's upload (e.g. fl.privacy's) replaces the weights
                upload = self._session.transform_upload(round_idx, received, upload, ctx.extras)
            if self.encoder is not None:  # fl.compression: the delta from ``received``, encoded, crosses instead
                upload, extras = self.encoder.encode(round_idx, received, upload, extras, self.state)
        mean = lambda xs: float(np.mean(xs)) if xs else float("nan")  # noqa: E731
        return ClientUpdate(
            client_id=self.client_id, params=upload, num_samples=self.num_train, steps=ctx.steps,
            loss=mean(losses), loss_parts={k: mean(v) for k, v in parts.items()},
            extras=extras, train_time_s=time.perf_counter() - t0,
        )

    # ------------------------------------------------------------------ evaluation model
    def eval_module(self, params: P.Params | None, personal: bool) -> torch.nn.Module:
        """The model to evaluate: ``params`` (global), or this client's personalised model."""
        module = copy.deepcopy(self.model)
        if personal and self.algorithm.eval_model == "personal" and "personal" in self.state:
            P.set_params(module, self.state["personal"])
        elif params is not None:
            P.set_params(module, params)
        if not personal:
            return module
        ctx = self._context(-1, module, params, {})
        for hook in self.algorithm.client_hooks:
            hook.personalize(ctx)
        ft = self.algorithm.finetune
        if ft is not None and self.num_train:
            rng = phase_rng("finetune", self.seed, self.client_id)
            train_local(ctx.model, self.task, ctx=ctx, hooks=ft.hooks, train_cfg=self.train_cfg, rng=rng,
                        epochs=self._epochs(ft), trainable=ft.trainable, inner_steps=ft.inner_steps)
        return ctx.model

    def personal_params(self) -> P.Params | None:
        return self.state.get("personal")

    # ------------------------------------------------------------------ checkpoints
    def get_state(self) -> dict[str, Any]:
        return {"state": copy.deepcopy(self.state), "last_global": self.last_global}

    def set_state(self, st: Mapping[str, Any]) -> None:
        self.state = copy.deepcopy(dict(st["state"]))
        self.last_global = st.get("last_global")
        self._personal_module = None

    # ------------------------------------------------------------------ the evaluated model, as weights
    def evaluated_params(self, params: P.Params | None) -> P.Params:
        """All weights of the model this client's personalised metrics score (:meth:`eval_module` of ``params``):
        FedPer / FedRep's received body with this client's head, +FT's fine-tuned model. A run logs it as the
        client's model; called through an executor's ``client_call`` (registered in ``CLIENT_CALLS``)."""
        return P.get_params(self.eval_module(params, personal=True))

    # ------------------------------------------------------------------ the round protocol
    def protocol_step(self, request: ProtocolRequest) -> Any:
        """One stage of this round's protocol (:mod:`fedrsu.fl.protocol`; e.g. fl.privacy's announcement,
        secure aggregation's keys, shares and unmasking): what it keeps (keys, seeds) stays in this client.
        Called through an executor's ``client_call`` (registered in ``CLIENT_CALLS``)."""
        self._session, reply = request.apply(self._session, self.client_id, self.num_train)
        return reply

    # ------------------------------------------------------------------ a host parking this client
    def round_session(self) -> Any:
        """What this client holds for the round in progress and never checkpoints (its protocol session, e.g.
        secure aggregation's keys and seeds): a process that parks the client between calls keeps it and hands
        it back with :meth:`resume_session` (``actors.client_actor``)."""
        return self._session

    def resume_session(self, session: Any) -> None:
        self._session = session


CLIENT_CALLS.add(FLClient.evaluated_params.__name__)
CLIENT_CALLS.add(FLClient.protocol_step.__name__)
