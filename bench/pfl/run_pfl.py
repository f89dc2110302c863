"""pfl side of ``bench/vs_pfl.py``: the workload of ``bench/flower/workload.py`` in pfl 0.6.0's single-process
``SimulatedBackend``.

Runs in its own venv (``build/pfl-venv``) with fedrsu on the path for the model, data and loss. pfl's parts:
a ``FederatedDataset`` of the 17 clients (``minimize_reuse`` sampling, 17 a round: every client every round),
``PyTorchModel`` whose federated variables are the backbone's parameters and its BatchNorm running statistics
(pfl federates only ``named_parameters`` unless told), ``FederatedAveraging`` with ``WeightByDatapoints``
(fedrsu's mean weighted by training pairs) and pfl's central SGD at lr 1. The per-step work is fedrsu's:
a client's dataset yields the batches fedrsu's ``RSUClient`` draws in that round (the same random stream,
``fedrsu.fl.client.phase_rng``), the loss is ``SceneFlowTask.loss`` and the local optimizer fedrsu's Adam.
What differs is pfl's own: its loop, its float32 sum of weighted differences, applied by ``torch.optim.SGD``.

    python bench/pfl/run_pfl.py OUT    # OUT.npz (final weights) and OUT.json (timings)
"""
from __future__ import annotations

import sys
import time

T_PROCESS = time.time()
import os  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "flower"))
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from pfl.aggregate.simulate import SimulatedBackend  # noqa: E402
from pfl.aggregate.weighting import WeightByDatapoints  # noqa: E402
from pfl.algorithm import FederatedAveraging, NNAlgorithmParams  # noqa: E402
from pfl.callback.base import TrainingProcessCallback  # noqa: E402
from pfl.data.dataset import Dataset  # noqa: E402
from pfl.data.federated_dataset import FederatedDataset  # noqa: E402
from pfl.data.sampling import get_user_sampler  # noqa: E402
from pfl.hyperparam import NNTrainHyperParams  # noqa: E402
from pfl.metrics import Metrics  # noqa: E402
from pfl.model.pytorch import PyTorchModel  # noqa: E402

from workload import now, save_result, workload_config  # noqa: E402


class SceneFlowModule(torch.nn.Module):
    """fedrsu's backbone with the ``loss`` and ``metrics`` pfl's ``PyTorchModel`` calls (``net.`` prefixes its names)."""

    def __init__(self, net: torch.nn.Module, task_of):
        super().__init__()
        self.net = net
        self._task_of = task_of  # client's SceneFlowTask for the loss (the loss config and device)

    def loss(self, pc1, pc2, static_prob=None, task=None):
        from fedrsu.data.training.batching import Batch

        self.net.train()
        loss, _ = self._task_of().loss(self.net, Batch(pc1=pc1, pc2=pc2, static_prob=static_prob))
        return loss

    def metrics(self, *args, **kw):
        return {}


class RoundBatches(Dataset):
    """One client's data in one round: the mini-batches fedrsu's client draws in that round, as pfl tensors."""

    def __init__(self, client, round_idx: int, train_cfg):
        super().__init__(raw_data=[np.zeros(client.num_train)], user_id=client.client_id)
        self.client, self.round_idx, self.train_cfg = client, round_idx, train_cfg

    def __len__(self) -> int:
        return self.client.num_train

    def iter(self, batch_size):  # noqa: A003 - pfl's name
        from fedrsu.fl.client import phase_rng
        from fedrsu.fl.local import planned_steps

        c = self.client
        rng = phase_rng("fit", c.seed, c.client_id, self.round_idx, "global", "all")  # FedAvg's one phase
        limit = planned_steps(c.task.batches_per_epoch(batch_size), self.train_cfg.local_epochs, self.train_cfg)
        done = 0
        while done < limit:
            for batch in c.task.epoch(batch_size, rng):
                yield {"pc1": batch.pc1, "pc2": batch.pc2,
                       **({} if batch.static_prob is None else {"static_prob": batch.static_prob})}
                done += 1
                if done >= limit:
                    break


class Clock(TrainingProcessCallback):
    """Wall times: training begins (ready for round 1) and each central iteration ends."""

    def __init__(self):
        self.t_begin = 0.0
        self.t_rounds: list[float] = []

    def on_train_begin(self, *, model) -> Metrics:
        self.t_begin = now()
        return Metrics()

    def after_central_iteration(self, aggregate_metrics, model, *, central_iteration):
        self.t_rounds.append(now())
        return False, Metrics()


def main(out: str) -> None:
    from fedrsu.common.tuning.memory import reuse_freed_memory
    from fedrsu.common.tuning.optim import Adam
    from fedrsu.fl.algorithms import build_algorithm
    from fedrsu.fl.plan import plan_clients
    from fedrsu.rsu.client import RSUClient
    from fedrsu.sceneflow.model import build_model, initial_params

    t_imports = now()
    torch.set_num_threads(1)
    reuse_freed_memory()  # the heap policy of fedrsu's client actors: same training speed on every side
    cfg = workload_config()
    algo = build_algorithm("fedavg")
    net = build_model(cfg)
    net.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in initial_params(cfg).items()})
    # each client's data, as fedrsu's client holds it, on the one shared backbone (pfl keeps one model)
    clients = {s.client_id: RSUClient(s, cfg, algo, model=net) for s in plan_clients(cfg, algo).specs}
    current = {"task": None}
    module = SceneFlowModule(net, lambda: current["task"])
    rounds_of: dict[str, int] = {}

    def make_dataset(user_id: str) -> RoundBatches:
        rnd = rounds_of.get(user_id, 0)
        rounds_of[user_id] = rnd + 1
        current["task"] = clients[user_id].task
        return RoundBatches(clients[user_id], rnd, cfg.train)

    model = PyTorchModel(module, local_optimizer_create=lambda params, lr: Adam(list(params), lr=lr,
                                                                               weight_decay=cfg.train.weight_decay),
                         central_optimizer=None)
    # BatchNorm's running statistics join the federated variables (integer counters stay local)
    buffers = {n: b for n, b in module.named_buffers() if b.is_floating_point()}
    model._variable_map.update(buffers)
    model._central_optimizer = torch.optim.SGD(list(model.variable_map.values()), lr=1.0)
    ids = list(clients)
    data = FederatedDataset(make_dataset, get_user_sampler("minimize_reuse", ids))
    backend = SimulatedBackend(training_data=data, val_data=None, postprocessors=[WeightByDatapoints()])
    params = NNAlgorithmParams(central_num_iterations=cfg.fl.rounds, evaluation_frequency=10**6,
                               train_cohort_size=len(ids), val_cohort_size=0)
    train = NNTrainHyperParams(local_learning_rate=cfg.train.lr, local_num_epochs=1,
                               local_batch_size=cfg.train.batch_size, local_max_grad_norm=cfg.train.grad_clip)
    clock = Clock()
    t0 = now()
    FederatedAveraging().run(algorithm_params=params, backend=backend, model=model, model_train_params=train,
                             callbacks=[clock], send_metrics_to_platform=False)
    t1 = now()
    final = {k.removeprefix("net."): v.detach().numpy().copy() for k, v in module.state_dict().items()}
    bounds = [clock.t_begin, *clock.t_rounds]
    save_result(out, final, {"harness": "pfl 0.6.0 SimulatedBackend", "process_start": T_PROCESS,
                             "imports_s": t_imports - T_PROCESS, "run_s": t1 - t0, "t_ready": clock.t_begin,
                             "startup_s": clock.t_begin - t0, "rounds_s": [b - a for a, b in zip(bounds, bounds[1:])],
                             "teardown_s": t1 - bounds[-1], "federated_keys": sorted(k.removeprefix("net.")
                                                                                      for k in model.variable_map),
                             "pid": os.getpid()})


if __name__ == "__main__":
    main(sys.argv[1])
