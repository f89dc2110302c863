"""GPU-aware resources without a GPU: bundles carry GPU shares and memory, the planner packs CPUs,
GPUs and memory together, requests no node can hold fail up front, and on a real Ray that
declares two GPUs (``ray.init(num_gpus=2)``, no CUDA on this machine) client actors get their
fractional GPU ids, ``device: auto`` falls back to the CPU and ``device: cuda`` fails at start
naming ``runtime.device``."""
import logging
from collections import Counter

import pytest

from fedrsu.config import ConfigError

from conftest import tiny_config

GIB = 2**30
NODE_STORE = 200 * 1024**2


# --------------------------------------------------------------------------- planning (no Ray)
def test_derived_gpu_shares_are_the_largest_clean_fraction_that_packs():
    from actors.resources import derive_resources

    cfg = tiny_config()
    one = derive_resources(cfg, 17, [2.0], [1.0])  # 17 client actors share one GPU
    assert one.client_gpus == 0.0588 and 17 * one.client_gpus <= 1.0
    two = derive_resources(cfg, 4, [2.0], [2.0])
    assert two.client_gpus == 0.5 and two.total_gpus == 2.0
    # two 16-core nodes with one GPU each: 9 clients per GPU, and a whole CPU each next to it
    split = derive_resources(cfg, 17, [16.0, 16.0], [1.0, 1.0])
    assert split.client_gpus == 0.1111 and split.client_cpus == 1.0
    # bundles: CPU always, GPU only when reserved, memory for every actor
    assert split.bundles[1] == {"CPU": 0.05, "memory": float(split.server_memory)}
    assert split.bundles[2] == {"CPU": 1.0, "GPU": 0.1111, "memory": float(split.client_memory)}
    cpu_only = derive_resources(cfg, 4, [2.0])
    assert cpu_only.client_gpus == 0 and all("GPU" not in b for b in cpu_only.bundles)
    assert derive_resources(tiny_config(runtime={"device": "cpu"}), 4, [2.0], [2.0]).client_gpus == 0
    assert derive_resources(tiny_config(runtime={"client_gpus": 0}), 4, [2.0], [2.0]).client_gpus == 0


def test_gpu_and_memory_requests_no_node_can_hold_fail_before_anything_starts():
    from actors.resources import ResourceError, derive_resources

    with pytest.raises(ConfigError) as err:
        derive_resources(tiny_config(runtime={"device": "cuda"}), 4, [16.0, 16.0])
    assert err.value.key == "runtime.device" and "no GPUs" in str(err.value) and "runtime.device=auto" in str(err.value)
    with pytest.raises(ConfigError) as err:
        derive_resources(tiny_config(runtime={"client_gpus": 2}), 4, [16.0, 16.0], [1.0, 1.0])
    assert err.value.key == "runtime.client_gpus" and "largest node has 1" in str(err.value)
    with pytest.raises(ResourceError, match=r"needs 8.5 GPUs .* the cluster has 2; lower runtime.client_gpus"):
        derive_resources(tiny_config(runtime={"client_gpus": 0.5}), 17, [16.0, 16.0], [1.0, 1.0])
    with pytest.raises(ConfigError) as err:
        derive_resources(tiny_config(runtime={"client_gpus": 0.5}), 4, [16.0])
    assert err.value.key == "runtime.client_gpus" and "no GPUs" in str(err.value)
    with pytest.raises(ConfigError) as err:
        derive_resources(tiny_config(runtime={"device": "cuda", "client_gpus": 0}), 4, [16.0], [1.0])
    assert err.value.key == "runtime.client_gpus"
    # 0.6 GPU per client: one per GPU, so 3 clients do not pack onto 2 GPUs though 1.8 < 2
    with pytest.raises(ResourceError, match=r"and 0.6 GPU .* \(room for 2 clients\)"):
        derive_resources(tiny_config(runtime={"client_gpus": 0.6}), 3, [16.0], [2.0])
    with pytest.raises(ConfigError) as err:
        derive_resources(tiny_config(runtime={"client_memory_gb": 30}), 4, [16.0], None, [24 * GIB])
    assert err.value.key == "runtime.client_memory_gb"
    # 2 x 4.8 GiB next to the server's 0.5 GiB overflow a 10 GiB node: memory packs with the rest
    with pytest.raises(ResourceError, match=r"fit into the memory .* \(room for 3 clients\); lower runtime.client_memory_gb"):
        derive_resources(tiny_config(runtime={"client_memory_gb": 4.8}), 4, [8.0, 8.0], None, [10 * GIB, 10 * GIB])
    with pytest.raises(ResourceError, match="GiB of memory"):  # paper FlowStep3D at batch 32 trains on the CPU here
        derive_resources(tiny_config(model={"backbone": "flowstep3d", "preset": "paper"}, data={"num_points": 4096},
                                     train={"batch_size": 32}), 4, [2.0], None, [24 * GIB])


def test_memory_estimate_counts_weights_and_the_activations_of_clients_training_at_once():
    from actors.resources import PROCESS_BYTES, estimate_client_memory, model_bytes

    paper = tiny_config(model={"backbone": "pointpwc", "preset": "paper"}, data={"num_points": 4096},
                        train={"batch_size": 32})
    assert model_bytes(paper) > 30e6  # PointPWC-Net paper: 7.7 M parameters
    on_cpu, on_gpu = estimate_client_memory(paper), estimate_client_memory(paper, on_gpu=True)
    assert on_gpu < 2 * GIB < 20 * GIB < on_cpu  # activations live in GPU memory on a GPU
    assert estimate_client_memory(paper, training_share=0.25) < on_cpu / 2
    tiny = estimate_client_memory(tiny_config())
    assert PROCESS_BYTES <= tiny < 1 * GIB  # the CPU tests' 4 actors fit a 2-core, 24 GiB box


def test_concurrency_window_follows_gpu_slots():
    from actors.resources import derive_resources, fit_window

    assert fit_window(4, 0.48, 0.0) == 2  # CPUs: two cores' worth of clients train at once
    assert fit_window(4, 0.48, 0.25) == 4  # a quarter GPU each on one GPU: 4 train at once
    assert fit_window(17, 0.11, 0.0588) == 17  # shares the user chose: each holds its own slot
    assert fit_window(17, 0.11, 0.0588, gpus_derived=True) == 1  # derived only to pack them on one GPU
    assert fit_window(17, 0.11, 0.1111, gpus_derived=True) == 2  # ... on two GPUs
    res = derive_resources(tiny_config(runtime={"client_gpus": 0.25}), 4, [2.0], [1.0])
    assert res.fit_window == 4 and res.client_cpus == 0.48


def test_bundles_are_matched_and_packed_by_cpu_gpu_and_memory():
    from actors.placement import assign_bundles
    from actors.resources import TrialResources
    from actors.sweep_driver import copies_that_fit

    res = TrialResources(server_cpus=0.5, client_cpus=0.5, num_clients=2, torch_threads=1, client_gpus=0.5,
                         client_memory=GIB, server_memory=GIB)
    specs = [res.client_bundle, res.server_bundle, res.client_bundle]  # same CPUs: only the GPU tells them apart
    assert assign_bundles(specs, res) == (1, (0, 2))
    gpu_trial = [{"CPU": 1.0}] + [{"CPU": 1.0, "GPU": 1.0}] * 2
    assert copies_that_fit(gpu_trial, [16.0, 16.0]) == 0
    assert copies_that_fit(gpu_trial, [16.0, 16.0], [1.0, 1.0]) == 1  # GPUs bind, not the 32 CPUs
    assert copies_that_fit(gpu_trial, [16.0, 16.0], [2.0, 2.0]) == 2
    assert copies_that_fit([{"CPU": 1.0, "memory": 8.0 * GIB}] * 2, [16.0], None, [20.0 * GIB]) == 1


def test_object_store_is_sized_from_the_largest_trials_uploads(tmp_path):
    from actors.launch import num_clients
    from actors.resources import model_bytes
    from actors.sweep_driver import DEFAULT_OBJECT_STORE, object_store_bytes
    from fedrsu.runs.grid import load_grid

    from conftest import write_grid

    grid = load_grid(write_grid(tmp_path / "g.yaml", {"model.backbone": ["flownet3d", "pointpwc"]},
                                model={"preset": "paper"}))
    big = next(t.config for t in grid.trials() if t.config.model.backbone == "pointpwc")
    need = 3 * num_clients(big) * model_bytes(big)
    assert object_store_bytes(grid) >= max(need, DEFAULT_OBJECT_STORE) > 0
    tiny = load_grid(write_grid(tmp_path / "t.yaml", {"seed": [0]}))
    assert object_store_bytes(tiny) == DEFAULT_OBJECT_STORE  # the floor


# --------------------------------------------------------------------------- a Ray that declares GPUs
@pytest.fixture(scope="module")
def ray_gpus():
    """A local Ray with 2 CPUs and 2 declared GPUs for this module; a Ray already running (the
    session's ``ray_local``) is shut down first and started again as it was afterwards."""
    ray = pytest.importorskip("ray")
    from actors.local_ray import init_local_ray

    was_running = ray.is_initialized()
    if was_running:
        ray.shutdown()
    init_local_ray(num_cpus=2, num_gpus=2, include_dashboard=False, object_store_memory=NODE_STORE, log_to_driver=False)
    yield ray
    ray.shutdown()
    if was_running:  # as tests/conftest.py's ray_local started it
        init_local_ray(num_cpus=2, include_dashboard=False, object_store_memory=NODE_STORE, log_to_driver=False)


def _smoke(**runtime):
    return tiny_config(data={"num_points": 64}, train={"max_local_steps": 1, "batch_size": 2},
                       eval={"max_pairs": 1, "batch_size": 1}, fl={"algorithm": "fedavg", "rounds": 1}, runtime=runtime)


@pytest.mark.slow
def test_clients_get_fractional_gpus_and_auto_falls_back_to_the_cpu(ray_gpus, caplog):
    from actors.launch import local_server, node_gpus, trial_resources

    assert node_gpus() == [2.0]
    derived = trial_resources(_smoke())  # 3 training + 1 unseen client actor on 2 GPUs: half a GPU each
    assert derived.num_clients == 4 and derived.client_gpus == 0.5 and derived.fit_window == 2  # one fit per GPU
    cfg = _smoke(client_gpus=0.5)  # the same share, chosen: each client holds its own GPU slot
    res = trial_resources(cfg)
    assert res.client_gpus == 0.5 and res.fit_window == 4
    with caplog.at_level(logging.INFO, logger="fedrsu.clients"), local_server(cfg, res) as exp:
        groups = [g for g in ray_gpus.util.placement_group_table().values() if g["state"] == "CREATED"]
        info = exp.executor.info
        exp.step()
        assert exp.last_record.arrived and exp.last_record.dropped == {}
        window = exp.executor.window
    assert len(groups) == 1
    placed = sorted(groups[0]["bundles"].values(), key=lambda b: b.get("GPU", 0))
    assert [b.get("GPU", 0) for b in placed] == [0, 0.5, 0.5, 0.5, 0.5]  # the server's bundle and 4 half GPUs
    assert all(b["memory"] > 0 for b in placed)
    assert window == 4  # GPU slots, not the CPU rule's 2
    ids = Counter(str(i) for v in info.values() for i in v["gpu_ids"])
    assert ids == Counter({"0": 2, "1": 2})  # each GPU holds two half-GPU clients
    for cid, v in info.items():
        assert len(v["gpu_ids"]) == 1 and v["gpu_share"] == 0.5
        assert v["cuda_visible_devices"] == str(v["gpu_ids"][0])
        assert v["requested_device"] == "auto" and v["device"] == "cpu"  # no CUDA here: auto took the CPU
    lines = [r.getMessage() for r in caplog.records if r.name == "fedrsu.clients"]
    assert len(lines) == 4 and all("device cpu (auto; GPU ids [" in ln and "CUDA is not available" in ln for ln in lines)


@pytest.mark.slow
def test_device_cuda_without_cuda_fails_at_client_start_naming_the_key(ray_gpus):
    from actors.launch import local_server, trial_resources
    from actors.ray_executor import ClientStartError

    cfg = _smoke(device="cuda")
    cfg = cfg.with_overrides({"data.clients": ["ips300/PC1"], "data.unseen_clients": []})
    res = trial_resources(cfg)  # the cluster declares GPUs: planning passes, the actor finds no CUDA
    assert res.client_gpus == 1.0
    with pytest.raises(ClientStartError) as err, local_server(cfg, res):
        pass
    assert "runtime.device" in str(err.value) and "cuda" in str(err.value)
