"""The server's side of ``fl.privacy``: one run's mechanism (:class:`PrivateAggregation`) and one
round's protocol and aggregate (:class:`PrivateRound`), a round protocol of :mod:`fedrsu.fl.protocol`.

The round loop (:func:`fedrsu.fl.round.run_round`) opens a round for the clients it asks to train,
lets it run the stages before training (:meth:`PrivateRound.prepare`: typed requests through the
executor's ``client_call``), lets them train, then asks the round for the aggregate in place of
``algorithm.aggregate``: the plain or unmasked sum of
the clients' update vectors (:mod:`fedrsu.fl.privacy.upload`), central Gaussian noise on the sum,
divided by the fixed expected number of clients under central DP (McMahan et al., ICLR 2018: the
sensitivity of the mean must not depend on who arrived) or by the arrived weight otherwise, and
added to the round's weights; the algorithm's server optimizer then takes its step as usual.
"""
from __future__ import annotations

import math
import pickle
import time
from typing import Any, Mapping

import numpy as np

from fedrsu.common import params as P
from fedrsu.common import tracking_schema as S
from fedrsu.fl.participation import clients_per_round
from fedrsu.fl.privacy.clipping import adaptive_clip_norm
from fedrsu.config.privacy import PrivacyConfig
from fedrsu.fl.privacy.quantize import dequantize, ring_dtype, ring_scale
from fedrsu.fl.privacy.secagg import SecAggError, SecAggServer
from fedrsu.fl.privacy.upload import (
    MASKED_KEY, VECTOR_KEY, BeginReply, BeginRequest, ReceiveRequest, ShareRequest, UnmaskRequest, UploadSpec,
    clip_norms, coordinate_scales,
)
from fedrsu.common.seeding import stable_seed
from fedrsu.fl.protocol import StageCall
from fedrsu.fl.wire import ClientFailure, ClientUpdate, FailureCause

STATE_KEY = "privacy"  # the server's privacy state in ServerState.hook_state (checkpointed): the clip norm


def wire_bytes(obj: Any) -> int:
    """Bytes of ``obj`` on the wire (its pickle, as Ray ships it)."""
    return len(pickle.dumps(obj, protocol=5))


class PrivateAggregation:
    """One run's privacy mechanism: who is sampled, the noise, the accountant and the budget.

    ``population`` training clients, ``participation`` of them per round (fixed-size sampling without
    replacement, ``overselect`` for over-selection), ``rounds`` rounds."""

    def __init__(self, cfg: PrivacyConfig, population: int, participation: float, rounds: int, seed: int,
                 overselect: float = 1.0):
        self.cfg, self.dp, self.seed, self.rounds = cfg, cfg.dp, seed, rounds
        self.population = population
        self.stage_timeout_s = cfg.secagg.timeout_s
        self.expected = clients_per_round(population, participation)
        self.sampled = min(population, math.ceil(self.expected * overselect - 1e-9))
        self.central = self.dp.mode == "central"
        self.local = self.dp.mode == "local"
        self.count_noise_std = ((self.dp.count_noise_std or self.expected / 20.0)
                                if self.central and self.dp.adaptive_clip else None)
        self.groups = 1 if self.dp.buffer_clip_norm is None else 2  # separately clipped parts: one Gaussian each
        self.noise_multiplier = 0.0
        if self.dp.mode != "off":
            # imported here: dp-accounting loads SciPy (~1.8 s, 660 modules), which runs without DP never need
            from fedrsu.fl.privacy import accountant

            self.accountant = accountant
            if self.dp.noise_multiplier is not None:
                self.noise_multiplier = float(self.dp.noise_multiplier)
            else:
                self.noise_multiplier = accountant.calibrate_noise(
                    self.dp.target_epsilon, self.dp.delta, population, self.sampled, rounds, self.count_noise_std,
                    self.local, self.groups)

    def epsilon(self, rounds_done: int) -> float:
        """Epsilon (at ``fl.privacy.dp.delta``) after ``rounds_done`` rounds; NaN without DP."""
        if self.dp.mode == "off":
            return math.nan
        return self.accountant.epsilon(self.noise_multiplier, self.population, self.sampled, rounds_done, self.dp.delta,
                                  self.count_noise_std, self.local, self.groups)

    def stops_before(self, rounds_done: int) -> bool:
        """True when the next round would take epsilon past ``target_epsilon`` (``on_target: stop``)."""
        dp = self.dp
        if dp.mode == "off" or dp.target_epsilon is None or dp.on_target != "stop":
            return False
        return self.epsilon(rounds_done + 1) > dp.target_epsilon

    def clip_norm(self, hook_state: Mapping[str, Any]) -> float:
        return float(hook_state.get(STATE_KEY, {}).get("clip_norm", self.dp.clip_norm))

    def open_round(self, round_idx: int, clients: list[str], params: P.Params, trainable: frozenset[str],
                   hook_state: dict[str, Any]) -> "PrivateRound":
        """The round of ``clients`` (``trainable``: the parameters, the rest are buffers); nothing is sent
        before :meth:`PrivateRound.prepare`."""
        return PrivateRound(self, round_idx, clients, params, trainable, hook_state)


class PrivateRound:
    """One round: its upload spec (built here, nothing sent), the stages before training (:meth:`prepare`),
    then :meth:`accept` and :meth:`aggregate` after it."""

    def __init__(self, run: PrivateAggregation, round_idx: int, clients: list[str], params: P.Params,
                 trainable: frozenset[str], hook_state: dict[str, Any]):
        t0 = time.perf_counter()
        self.run, self.round, self.clients, self.hook_state = run, round_idx, list(clients), hook_state
        self.call: StageCall | None = None
        cfg, dp = run.cfg, run.dp
        # under DP the clipped vector holds float entries only (a counter such as BatchNorm's num_batches_tracked
        # keeps the round's value); secure aggregation alone sums every entry, as FedAvg averages them
        self.keys = tuple(k for k, v in params.items() if P.is_float(v) or dp.mode == "off")
        self.shapes = {k: np.asarray(params[k]).shape for k in self.keys}
        self.sizes = [int(np.asarray(params[k]).size) for k in self.keys]
        self.size = sum(self.sizes)
        self.clip = run.clip_norm(hook_state) if dp.mode != "off" else None
        self.bytes_up = self.bytes_down = 0
        self.dropped: dict[str, ClientFailure] = {}
        noise_seed = stable_seed("privacy-noise", run.seed, round_idx) if dp.seeded_noise else None
        sec = cfg.secagg
        buffers = frozenset(k for k in self.keys if k not in trainable)
        split = dp.buffer_clip_norm is not None and bool(buffers)
        local_z = run.noise_multiplier if run.local else 0.0
        group_clip = {k: (dp.buffer_clip_norm if split and k in buffers else self.clip) for k in self.keys}
        bounds = tuple((sec.clip_value if k in trainable else sec.buffer_clip_value) if self.clip is None
                       else group_clip[k] * (1.0 + 8.0 * local_z) for k in self.keys)
        self.spec = UploadSpec(
            round=round_idx, keys=self.keys, weighted=dp.mode == "off", clip_norm=self.clip,
            buffer_clip_norm=dp.buffer_clip_norm if split else None, buffer_keys=buffers if split else frozenset(),
            indicator=run.count_noise_std is not None, local_noise_multiplier=local_z, noise_seed=noise_seed,
            secagg_bits=sec.bits if sec.enabled else None, bounds=bounds)
        self.noise_rng = np.random.default_rng(noise_seed)
        self.participants: list[str] = []
        self.secagg: SecAggServer | None = None
        self.protocol_s = time.perf_counter() - t0

    def prepare(self, call: StageCall) -> dict[str, ClientFailure]:
        """Announce the round and run the stages before training (secure aggregation's key advertisement and
        share routing); the clients that failed a stage (they do not train)."""
        t0 = time.perf_counter()
        self.call = call
        replies = self._stage({c: BeginRequest(self.spec) for c in self.clients})
        self.participants = [c for c in self.clients if c in replies]
        if self.run.cfg.secagg.enabled:
            self._setup_secagg(replies)
        self.protocol_s += time.perf_counter() - t0
        left_out = {c: ClientFailure.missing(c) for c in self.clients
                    if c not in self.participants and c not in self.dropped}
        return {**self.dropped, **left_out}

    def _stage(self, requests: Mapping[str, Any]) -> dict[str, Any]:
        self.bytes_down += sum(wire_bytes(r) for r in requests.values())
        got = self.call(requests)
        replies = {c: r for c, r in got.items() if not isinstance(r, ClientFailure)}
        self.bytes_up += sum(wire_bytes(r) for r in replies.values())
        for c, failure in got.items():
            if isinstance(failure, ClientFailure):
                self.dropped.setdefault(c, failure)
        return replies

    def _setup_secagg(self, begin: Mapping[str, BeginReply]) -> None:
        sec = self.run.cfg.secagg
        self.secagg = SecAggServer(self.round, sec.bits, sec.threshold, sec.neighbours)
        setup = self.secagg.setup({c: begin[c].advert for c in self.participants})
        # a client's coordinate of key k is at most w * bound_k; its weight w; its indicator 1
        weights = sum(begin[c].weight for c in self.participants)
        n = len(self.participants)
        totals = [weights * b for b in self.spec.bounds] + [weights] + [float(n)] * (self.spec.extra - 1)
        self.scales = ring_scale(sec.bits, np.array(totals), n)
        scales = tuple(float(s) for s in self.scales)
        messages = self._stage({c: ShareRequest(self.secagg.view(c), scales) for c in setup.roster})
        inboxes = self.secagg.route(messages)
        acks = self._stage({c: ReceiveRequest(inboxes[c], tuple(self.secagg.within(c, self.secagg.u2)))
                            for c in self.secagg.u2})
        self.participants = [c for c in self.secagg.u2 if c in acks]

    # ------------------------------------------------------------------ after training
    def accept(self, updates: Mapping[str, ClientUpdate]) -> dict[str, ClientFailure]:
        """Clients whose upload is not this round's private update (they count as failed): the server
        never aggregates weights that skipped the privacy transform."""
        key = MASKED_KEY if self.secagg is not None else VECTOR_KEY
        want = self.size + self.spec.extra
        out = {}
        for c, u in updates.items():
            up = u.params
            arr = None if up is None or set(up) != {key} else np.asarray(up[key])
            not_ring = self.secagg is not None and arr is not None and arr.dtype != ring_dtype(self.spec.secagg_bits)
            if arr is None or arr.shape != (want,) or not_ring:
                out[c] = ClientFailure(c, f"privacy: the upload is not round {self.round}'s private update "
                                          f"({key}, {want} values)", FailureCause.ERROR)
        return out

    def _sum(self, uploads: Mapping[str, P.Params]) -> np.ndarray:
        if self.secagg is None:
            return np.sum([np.asarray(u[VECTOR_KEY], dtype=np.float64) for u in uploads.values()], axis=0)
        masked = {c: u[MASKED_KEY] for c, u in uploads.items() if c in self.secagg.u2}
        survivors, dropped = self.secagg.split(list(masked))
        sa = self.secagg
        replies = self._stage({c: UnmaskRequest(tuple(sa.within(c, survivors)), tuple(sa.within(c, dropped)))
                               for c in survivors})
        return dequantize(self.secagg.unmask(masked, replies), coordinate_scales(self.scales, self.sizes),
                          self.spec.secagg_bits)

    def aggregate(self, updates: list[ClientUpdate], params: P.Params, algorithm_aggregate=None) -> P.Params:
        """The round's new (averaged) weights from the clients' private uploads, for the server optimizer
        (in place of the algorithm's aggregate, which ``algorithm_aggregate`` would compute)."""
        t0 = time.perf_counter()
        run, d = self.run, self.size
        total = self._sum({u.client_id: u.params for u in updates})
        delta, weight = total[:d], float(total[d])
        metrics = {} if run.dp.mode == "off" else {S.PRIVACY_EPSILON: run.epsilon(self.round + 1)}
        if run.central:
            stds = run.noise_multiplier * clip_norms(self.spec, params)
            delta = delta + self.noise_rng.normal(0.0, 1.0, d) * stds
            denominator = float(run.expected)
            metrics.update({S.PRIVACY_NOISE_STD: run.noise_multiplier * self.clip})
        else:
            if not self.spec.weighted:  # local DP: every client weighs 1, so the mean is over the arrived clients
                weight = float(len(updates))  # (the uploaded 1s may have crossed a lossy fl.compression codec)
            if weight <= 0:
                raise SecAggError(f"round {self.round}: the aggregated weight is {weight}")
            denominator = weight
        if run.count_noise_std is not None:
            share = (float(total[d + 1]) + self.noise_rng.normal(0.0, run.count_noise_std)) / run.expected
            new_clip = adaptive_clip_norm(self.clip, share, run.dp.target_quantile, run.dp.clip_lr)
            self.hook_state[STATE_KEY] = {"clip_norm": new_clip}
            metrics[S.PRIVACY_UNCLIPPED_SHARE] = share
        if self.clip is not None:
            metrics.update({S.PRIVACY_CLIP_NORM: self.clip, S.PRIVACY_NOISE_MULTIPLIER: run.noise_multiplier})
        mean = delta / denominator
        out: P.Params = {}
        offset = 0
        for k, n in zip(self.keys, self.sizes):
            value = np.asarray(params[k], dtype=np.float64) + mean[offset:offset + n].reshape(self.shapes[k])
            if k.endswith("running_var"):
                value = np.maximum(value, 0.0)  # post-processing: noise must not make a variance negative
            ref = np.asarray(params[k])
            out[k] = value.astype(ref.dtype) if P.is_float(ref) else np.rint(value).astype(ref.dtype)
            offset += n
        self.protocol_s += time.perf_counter() - t0
        self._metrics = metrics
        return out

    def metrics(self) -> dict[str, float]:
        """The round's privacy metrics: epsilon, the clip norm and noise, and the protocol's cost."""
        return {**getattr(self, "_metrics", {}), S.COMM_PRIVACY_BYTES_UP: float(self.bytes_up),
                S.COMM_PRIVACY_BYTES_DOWN: float(self.bytes_down), S.TIME_PRIVACY_S: self.protocol_s}
