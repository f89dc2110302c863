"""The RSU client actor: one per client, holding its shard and model for the whole run."""
from __future__ import annotations

import os
from typing import Any

import ray
import torch

from fedrsu.client import RSUClient
from fedrsu.config import config_from_dict
from fedrsu.plan import ClientSpec


def _cancelled() -> bool:
    ctx = ray.get_runtime_context()
    return bool(getattr(ctx, "is_canceled", lambda: False)())


@ray.remote
class RSUClientActor:
    def __init__(self, spec: ClientSpec, cfg_dict: dict[str, Any], torch_threads: int):
        torch.set_num_threads(torch_threads)
        self.client = RSUClient(spec, config_from_dict(cfg_dict))

    def ready(self) -> dict[str, Any]:
        return {"client_id": self.client.spec.client_id, "num_train": self.client.num_train,
                "num_test": len(self.client.test_pairs), "node_id": ray.get_runtime_context().get_node_id(),
                "pid": os.getpid()}

    def planned_steps(self) -> int:
        return self.client.planned_steps()

    def fit(self, round_idx: int, params, extras, max_steps: int | None):
        # ``params`` arrives resolved from the round's single ObjectRef (a read-only view)
        return self.client.fit(round_idx, params, extras, max_steps, should_stop=_cancelled)

    def evaluate(self, params, personal: bool):
        return self.client.evaluate(params, personal)

    def personal_params(self):
        return self.client.personal_params()

    def get_state(self):
        return self.client.get_state()

    def set_state(self, state) -> None:
        self.client.set_state(state)
