"""Flower side of ``bench/vs_flower.py``: the same workload in Flower 1.42's Simulation Engine.

Runs in its own venv (``flwr[simulation]==1.42`` pins ``ray==2.55.1``) with fedrsu on the
path for the model, data and client code. Message API: a ``ClientApp`` whose train function
runs fedrsu's ``RSUClient.fit`` (each actor process keeps its clients' data and models across
calls, as a careful Flower user would), a ``ServerApp`` running ``FedAvg.start``. The
aggregation is fedrsu's weighted mean in client order, so both harnesses compute the same
arithmetic; ``run_simulation`` with one CPU per client actor (2 actors on 2 cores).
"""
from __future__ import annotations

import sys
import time

T_PROCESS = time.time()
import os  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
os.environ.setdefault("FLWR_TELEMETRY_ENABLED", "0")
os.environ.setdefault("FLWR_DISABLE_UPDATE_CHECK", "1")
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")

import numpy as np  # noqa: E402
from flwr.app import Array, ArrayRecord, Context, Message, MetricRecord, RecordDict  # noqa: E402
from flwr.clientapp import ClientApp  # noqa: E402
from flwr.serverapp import Grid, ServerApp  # noqa: E402
from flwr.serverapp.strategy import FedAvg  # noqa: E402
from flwr.simulation import run_simulation  # noqa: E402

from workload import now, save_result, workload_config  # noqa: E402

_CLIENTS: dict[int, object] = {}  # per actor process: partition id -> fedrsu RSUClient (data + model)


def to_record(params: dict[str, np.ndarray]) -> ArrayRecord:
    return ArrayRecord({k: Array.from_numpy_ndarray(np.ascontiguousarray(v)) for k, v in params.items()})


_SHAPES: dict[str, tuple] = {}


def from_record(record: ArrayRecord) -> dict[str, np.ndarray]:
    """Back to named arrays in the model's shapes (Flower's Array turns 0-d buffers into shape (1,))."""
    if not _SHAPES:
        from fedrsu.sceneflow.model import initial_params

        _SHAPES.update({k: v.shape for k, v in initial_params(workload_config()).items()})
    return {k: a.numpy().reshape(_SHAPES[k]) for k, a in record.items()}


def rsu_client(pid: int):
    if pid not in _CLIENTS:
        import torch

        from fedrsu.fl.algorithms import build_algorithm
        from fedrsu.rsu.client import RSUClient
        from fedrsu.common.tuning.memory import reuse_freed_memory
        from fedrsu.fl.plan import plan_clients

        torch.set_num_threads(1)
        reuse_freed_memory()  # the heap policy fedrsu's client actors use: same training speed on both sides
        cfg = workload_config()
        algo = build_algorithm("fedavg")
        _CLIENTS[pid] = RSUClient(plan_clients(cfg, algo).specs[pid], cfg, algo)
    return _CLIENTS[pid]


client_app = ClientApp()


@client_app.train()
def train(msg: Message, context: Context) -> Message:
    import torch

    t0 = now()
    torch.set_num_threads(1)
    pid = int(context.node_config["partition-id"])
    client = rsu_client(pid)
    rnd = int(msg.content["config"]["server-round"]) - 1  # fedrsu counts rounds from 0 (its batch RNG streams)
    upd = client.fit(rnd, from_record(msg.content["arrays"]), {})
    metrics = MetricRecord({"num-examples": upd.num_samples, "train_loss": upd.loss, "pid": pid, "t_start": t0,
                            "t_end": now()})
    return Message(content=RecordDict({"arrays": to_record(upd.params), "metrics": metrics}), reply_to=msg)


class TimedFedAvg(FedAvg):
    """FedAvg with fedrsu's aggregation (weighted mean in client order) and round timestamps."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.t_configure: list[float] = []
        self.t_aggregate: list[float] = []
        self.first_client: list[float] = []
        self.losses: list[float] = []

    def configure_train(self, server_round, arrays, config, grid):
        self.t_configure.append(now())
        return super().configure_train(server_round, arrays, config, grid)

    def aggregate_train(self, server_round, replies):
        from fedrsu.common.params import weighted_average

        valid, _ = self._check_and_log_replies(replies, is_train=True)
        contents = sorted((m.content for m in valid), key=lambda c: c["metrics"]["pid"])
        params = weighted_average([from_record(c["arrays"]) for c in contents],
                                  [float(c["metrics"]["num-examples"]) for c in contents])
        self.first_client.append(min(c["metrics"]["t_start"] for c in contents))
        self.losses.append(float(np.mean([c["metrics"]["train_loss"] for c in contents])))
        self.t_aggregate.append(now())
        return to_record(params), MetricRecord({"train_loss": self.losses[-1]})


server_app = ServerApp()
STATE: dict = {}


@server_app.main()
def main_server(grid: Grid, context: Context) -> None:
    from fedrsu.sceneflow.model import initial_params

    n = len(workload_config().data.clients)
    strategy = TimedFedAvg(fraction_train=1.0, fraction_evaluate=0.0, min_train_nodes=n, min_available_nodes=n)
    result = strategy.start(grid=grid, initial_arrays=to_record(initial_params(workload_config())),
                            num_rounds=workload_config().fl.rounds)
    STATE["params"] = from_record(result.arrays)
    STATE["strategy"] = strategy


def main(out: str, raytmp: str) -> None:
    t_imports = now()
    t0 = now()
    run_simulation(server_app=server_app, client_app=client_app, num_supernodes=len(workload_config().data.clients),
                   backend_config={"client_resources": {"num_cpus": 1, "num_gpus": 0.0}, "init_args": {"_temp_dir": raytmp}})
    t1 = now()
    s = STATE["strategy"]
    rounds = [b - a for a, b in zip(s.t_configure, s.t_aggregate)]
    save_result(out, STATE["params"], {"harness": "flower", "process_start": T_PROCESS, "imports_s": t_imports - T_PROCESS,
                                       "run_s": t1 - t0, "startup_s": s.first_client[0] - t0, "rounds_s": rounds,
                                       "teardown_s": t1 - s.t_aggregate[-1], "train_loss": s.losses})


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
