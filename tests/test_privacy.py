"""Raw points never leave an RSU: record everything the server process receives from its
client actors during a whole run (start-up, training, evaluation, checkpoints) and show that
it holds weights and numbers only, and none of the clients' points or flows."""
import dataclasses

import numpy as np
import pytest
import torch

from fedrsu.sceneflow.model import build_model
from fedrsu.data.training.sources import load_client_data
from fedrsu.fl.metric_sums import MetricSums
from fedrsu.fl.wire import ClientFailure, ClientUpdate, EvalResult

from conftest import tiny_config

pytestmark = pytest.mark.slow

CLIENTS = ["dair_v2x/yizhuang02", "ips300/PC1"]  # the first has a camera: multi-modal loss (static probability)
UNSEEN: list[str] = []
RECEIVED_TYPES = (ClientUpdate, EvalResult, MetricSums, ClientFailure)


def arrays_in(obj, path=()):
    """Every array in a received object, with its path; fails on any type a client should never send."""
    if isinstance(obj, np.ndarray):
        yield path, obj
    elif isinstance(obj, torch.Tensor):
        yield path, obj.numpy()
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from arrays_in(v, path + (k,))
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            yield from arrays_in(v, path + (i,))
    elif dataclasses.is_dataclass(obj):
        assert isinstance(obj, RECEIVED_TYPES), f"the server received a {type(obj).__name__} at {path}"
        for f in dataclasses.fields(obj):
            yield from arrays_in(getattr(obj, f.name), path + (f.name,))
    else:
        assert isinstance(obj, (int, float, str, bool, type(None), np.generic)), f"unexpected {type(obj)} at {path}"


def row_keys(rows: np.ndarray) -> np.ndarray:
    """One integer per float32 xyz row (bit patterns of x and y; z checked on a match)."""
    bits = np.ascontiguousarray(rows, dtype=np.float32).view(np.uint32).astype(np.uint64)
    return (bits[:, 0] << np.uint64(32)) | bits[:, 1]


def test_the_server_receives_weights_and_numbers_never_points(ray_local, monkeypatch):
    import ray

    from actors.launch import local_server

    received = []
    real_get = ray.get

    def recording_get(refs, *args, **kwargs):
        out = real_get(refs, *args, **kwargs)
        received.append(out)
        return out

    monkeypatch.setattr(ray, "get", recording_get)
    cfg = tiny_config(data={"clients": CLIENTS, "unseen_clients": UNSEEN, "num_points": 64},
                      loss={"multimodal_clients": 1}, train={"max_local_steps": 2, "batch_size": 2},
                      eval={"max_pairs": 2, "batch_size": 2}, fl={"algorithm": "scaffold", "rounds": 2})
    with local_server(cfg) as exp:
        exp.run()
        exp.checkpoint()
    monkeypatch.setattr(ray, "get", real_get)
    updates = [u for r in received for u in (r if isinstance(r, list) else [r]) if isinstance(u, ClientUpdate)]
    assert len(updates) == 4 and all(u.extras for u in updates)  # 2 rounds x 2 clients, SCAFFOLD's delta c rides along

    # every point of every client (training and test splits), and every moving point's flow
    rows = []
    for cid in CLIENTS + UNSEEN:
        data = load_client_data(cfg.data, cid)
        for pair in data.train + data.test:
            rows += [pair.pc1, pair.pc2] + ([pair.flow[np.abs(pair.flow).sum(1) > 0]] if pair.flow is not None else [])
    points = np.concatenate(rows).astype(np.float32)
    assert len(points) > 5_000
    point_keys = np.unique(row_keys(points))

    shapes = {k: tuple(v.shape) for k, v in build_model(cfg).state_dict().items()}
    matches, checked = 0, 0
    for obj in received:
        for path, arr in arrays_in(obj):
            if "params" in path or "extras" in path:  # uploads: model-shaped weights, keyed by their names
                assert shapes.get(path[-1]) == arr.shape, path
            if arr.dtype.kind != "f" or arr.size < 3:
                continue
            flat = arr.astype(np.float32).ravel()
            for offset in range(3):
                n = (flat.size - offset) // 3
                triples = flat[offset: offset + 3 * n].reshape(n, 3)
                hit = np.isin(row_keys(triples), point_keys)
                checked += n
                for t in triples[hit]:
                    matches += int(np.any(np.all(points == t, axis=1)) and np.any(t != 0))
    assert checked > 100_000 and matches == 0
