"""Evaluation protocols (paper Sec. V-A/B/D).

- Seen clients: the global model on the union of the training clients' test splits.
- Unseen clients: the global model on the union of the held-out clients' test splits.
- Personalised: each client's own model on its own test split; mean and std over clients,
  logged per client as ``client/<id>/<metric>``; the improved ratio (share of clients better
  than their Local model, paper Table 4 "Imp.") compares two runs' logged metrics:
  :func:`improved_ratio`.
Local learning has no global model: seen metrics use each client's own model; unseen
metrics average, over the clients' models, each model's union metrics on unseen clients.
A population evaluates its fixed, seeded subset of seen clients (``plan.seen``, from
``data.population.eval_clients``) and averages Local's unseen metrics over their models only.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np

from fedrsu.common import params as P
from fedrsu.common import tracking_schema as S
from fedrsu.fl.algorithm import Algorithm
from fedrsu.fl.execution import ClientExecutor
from fedrsu.fl.wire import EvalResult
from fedrsu.fl.metric_sums import personalized_summary, union
from fedrsu.fl.plan import ClientPlan


def _ok(results: dict) -> dict[str, EvalResult]:
    return {c: r for c, r in results.items() if isinstance(r, EvalResult)}


def _scoped(scope: str, values: dict[str, float]) -> dict[str, float]:
    return {S.eval_metric(scope, k): v for k, v in values.items()}


def _zero_flow(scope: str, results: list[EvalResult]) -> dict[str, float]:
    """Zero flow's metrics on the test points the model was scored on (the reference row of the tables)."""
    sums = [r.zero_flow for r in results if r.zero_flow is not None]
    if not sums:
        return {}
    return {S.zero_flow_metric(scope, k): v for k, v in union(sums).means().items()}


def _validation(executor: ClientExecutor, algorithm: Algorithm, plan: ClientPlan, global_params: P.Params) -> dict[str, float]:
    """``val/seen/*``: the models the seen metrics score (the global one; Local: each client's own), on the seen
    clients' validation splits (``data.val_share``; none: nothing)."""
    holders = [s.client_id for s in plan.specs if s.val_source]
    if not holders:
        return {}
    local = algorithm.upload == "none"
    results = _ok(executor.evaluate(holders, None if local else global_params, personal=local, split="val"))
    return {S.val_metric(k): v for k, v in union([r.sums for r in results.values()]).means().items()}


def evaluate_models(executor: ClientExecutor, algorithm: Algorithm, plan: ClientPlan, global_params: P.Params) -> dict[str, float]:
    out: dict[str, float] = {}
    seen, unseen = list(plan.seen), list(plan.unseen)
    if algorithm.upload == "none":
        per_client = _ok(executor.evaluate(seen, None, personal=True))
        out.update(_scoped(S.SEEN, union([r.sums for r in per_client.values()]).means()))
        out.update(_zero_flow(S.SEEN, list(per_client.values())))
        if unseen:
            model_means = []
            owners = plan.population if plan.unseen_models is None else plan.unseen_models
            for _, p in sorted(executor.personal_params(list(owners)).items()):
                if p is not None:
                    res = _ok(executor.evaluate(unseen, p, personal=False))
                    model_means.append(union([r.sums for r in res.values()]).means())
                    if not model_means[1:]:  # zero flow is the same for every model
                        out.update(_zero_flow(S.UNSEEN, list(res.values())))
            if model_means:
                keys = set.intersection(*(set(m) for m in model_means))
                out.update(_scoped(S.UNSEEN, {k: float(np.mean([m[k] for m in model_means])) for k in sorted(keys)}))
    else:
        results = _ok(executor.evaluate(seen + unseen, global_params, personal=False))
        out.update(_scoped(S.SEEN, union([results[c].sums for c in seen if c in results]).means()))
        out.update(_zero_flow(S.SEEN, [results[c] for c in seen if c in results]))
        if unseen:
            out.update(_scoped(S.UNSEEN, union([results[c].sums for c in unseen if c in results]).means()))
            out.update(_zero_flow(S.UNSEEN, [results[c] for c in unseen if c in results]))
        per_client = _ok(executor.evaluate(seen, global_params, personal=True)) if algorithm.personalizes else {
            c: results[c] for c in seen if c in results}
    out.update(_validation(executor, algorithm, plan, global_params))
    client_means = {c: r.sums.means() for c, r in per_client.items() if r.sums.num_pairs}
    for c, m in client_means.items():
        out.update({S.client_metric(c, k): v for k, v in m.items()})
    out.update({S.pfl_metric(k): v for k, v in personalized_summary(client_means).items()})
    return out


client_metrics = S.client_metrics  # ``{"client/<id>/<metric>": v}`` -> ``{id: {metric: v}}`` (the schema's parser)


def improved_ratio(run: Mapping[str, float], local: Mapping[str, float]) -> dict[str, float]:
    """pFL summary of ``run`` with the improved ratio against the ``local`` run (paper Table 4).

    Both are one round's flat metrics (e.g. the last logged round of each MLflow run);
    only clients present in both count. Returns ``<metric>_mean/_std/_improved_ratio``.
    """
    mine, base = client_metrics(run), client_metrics(local)
    common = sorted(set(mine) & set(base))
    if not common:
        raise ValueError("the two runs share no client metrics ('client/<id>/<metric>' keys)")
    out = personalized_summary({c: mine[c] for c in common}, {c: base[c] for c in common})
    out["clients"] = float(len(common))
    return out
