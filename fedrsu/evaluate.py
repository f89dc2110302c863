"""Evaluation protocols (paper Sec. V-A/B/D).

- Seen clients: the global model on the union of the training clients' test splits.
- Unseen clients: the global model on the union of the held-out clients' test splits.
- Personalised: each client's own model on its own test split; mean and std over clients
  (the improved ratio against Local is computed across runs, see
  :func:`fedrsu.metrics.personalized_summary`).
Local learning has no global model: seen metrics use each client's own model; unseen
metrics average, over the clients' models, each model's union metrics on unseen clients.
"""
from __future__ import annotations

import numpy as np

from fedrsu import params as P
from fedrsu.algorithm import Algorithm
from fedrsu.execution import ClientExecutor, EvalResult
from fedrsu.metrics import personalized_summary, union
from fedrsu.plan import ClientPlan


def _ok(results: dict) -> dict[str, EvalResult]:
    return {c: r for c, r in results.items() if isinstance(r, EvalResult)}


def _prefixed(prefix: str, values: dict[str, float]) -> dict[str, float]:
    return {f"{prefix}/{k}": v for k, v in values.items()}


def evaluate_models(executor: ClientExecutor, algorithm: Algorithm, plan: ClientPlan, global_params: P.Params) -> dict[str, float]:
    out: dict[str, float] = {}
    seen, unseen = list(plan.seen), list(plan.unseen)
    if algorithm.upload == "none":
        per_client = _ok(executor.evaluate(seen, None, personal=True))
        out.update(_prefixed("seen", union([r.sums for r in per_client.values()]).means()))
        if unseen:
            model_means = []
            for _, p in sorted(executor.personal_params(list(plan.population)).items()):
                if p is not None:
                    res = _ok(executor.evaluate(unseen, p, personal=False))
                    model_means.append(union([r.sums for r in res.values()]).means())
            if model_means:
                keys = set.intersection(*(set(m) for m in model_means))
                out.update({f"unseen/{k}": float(np.mean([m[k] for m in model_means])) for k in sorted(keys)})
    else:
        results = _ok(executor.evaluate(seen + unseen, global_params, personal=False))
        out.update(_prefixed("seen", union([results[c].sums for c in seen if c in results]).means()))
        if unseen:
            out.update(_prefixed("unseen", union([results[c].sums for c in unseen if c in results]).means()))
        per_client = _ok(executor.evaluate(seen, global_params, personal=True)) if algorithm.personalizes else {
            c: results[c] for c in seen if c in results}
    client_means = {c: r.sums.means() for c, r in per_client.items() if r.sums.num_pairs}
    for c, m in client_means.items():
        out.update(_prefixed(f"client/{c}", m))
    out.update(_prefixed("pfl", personalized_summary(client_means)))
    return out

