"""What a trial reserves: one bundle for the server actor and one per client actor.

A bundle holds ``CPU``, ``GPU`` (only when the actor gets a share) and ``memory`` (bytes of host
memory, so Ray does not over-commit a node with large presets). Resources follow the cluster and
the config:

- ``runtime.client_cpus: null`` shares the nodes' CPUs among the trial's actors (so a 2-core
  laptop and a 64-core cluster both run without edits);
- ``runtime.client_gpus: null`` shares the cluster's GPUs among the client actors: the largest
  share ``1/k`` (rounded down to Ray's 1e-4 resource grain) with which every client bundle
  packs into the nodes next to its CPUs; none on a CPU cluster or with ``runtime.device: cpu``;
- ``runtime.client_memory_gb: null`` reserves :func:`estimate_client_memory`: the process, copies
  of the weights and, training on the CPU, the activations of the clients that train at once.

A request that no node can hold (a client larger than every node, more than the cluster has,
bundles that do not pack, ``device: cuda`` on a cluster without GPUs) is an error raised
before anything starts, never a silent pending actor. Pure: no Ray here.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from functools import lru_cache

from fedrsu.config import MIN_CLIENT_CPUS, ConfigError, ExperimentConfig

GPU_GRAIN = 1e-4  # Ray keeps fractional resources to 4 decimals; shares are rounded down to it
EPS = 1e-9
MiB, GiB = 2**20, 2**30

# Host-memory estimate of one actor (a documented rule of thumb, not a measurement of the run):
PROCESS_BYTES = 512 * MiB  # a client or server actor before its model: Python, torch, the Ray worker, a shard
CLIENT_WEIGHT_COPIES = 16  # weights, gradients, Adam's two moments, the round's global weights, the rollback
#                            copy, a personal model with its own gradients and moments (Ditto, pFedMe), the update
SERVER_WEIGHT_COPIES = 8  # global weights, server optimiser state, checkpoint copy; plus 2 per client (update, state)
# Peak memory of a training step's activations per point of one cloud of one pair of the batch, on the
# CPU: docs/RESULTS.md ("Speed on this session's machine", peak MB of a batch-2 step at 4,096 points),
# rounded up. Other presets or model.options take the backbone's largest value (unknown backbones: the max).
ACTIVATION_KIB_PER_POINT = {
    ("flownet3d", "paper"): 56, ("flownet3d", "tiny"): 16,
    ("flowstep3d", "paper"): 408, ("flowstep3d", "tiny"): 64,
    ("pointpwc", "paper"): 224, ("pointpwc", "tiny"): 56,
}


class ResourceError(ValueError):
    """The requested resources can never be satisfied by this cluster."""


@dataclass(frozen=True)
class TrialResources:
    server_cpus: float
    client_cpus: float
    num_clients: int
    torch_threads: int
    strategy: str = "PACK"  # placement-group strategy (runtime.placement)
    client_gpus: float = 0.0  # GPU share of each client actor (0: none)
    server_gpus: float = 0.0
    client_memory: int = 0  # bytes of host memory per client actor (0: not reserved)
    server_memory: int = 0
    model_bytes: int = 0  # bytes of the model's weights (what one upload carries)
    gpus_derived: bool = False  # client_gpus was derived from the cluster (runtime.client_gpus: null)

    @property
    def server_bundle(self) -> dict[str, float]:
        return bundle(self.server_cpus, self.server_gpus, self.server_memory)

    @property
    def client_bundle(self) -> dict[str, float]:
        return bundle(self.client_cpus, self.client_gpus, self.client_memory)

    @property
    def bundles(self) -> list[dict[str, float]]:
        # bundle 0 is the (idle) Tune trainable itself: empty, so it is dropped by Tune
        return [{}] + [self.server_bundle] + [self.client_bundle] * self.num_clients

    @property
    def total_cpus(self) -> float:
        return self.server_cpus + self.client_cpus * self.num_clients

    @property
    def total_gpus(self) -> float:
        return self.server_gpus + self.client_gpus * self.num_clients

    @property
    def total_memory(self) -> int:
        return self.server_memory + self.client_memory * self.num_clients

    @property
    def fit_window(self) -> int:
        """Clients that train at once unless ``runtime.max_concurrent_fits`` says otherwise."""
        return fit_window(self.num_clients, self.client_cpus, self.client_gpus, self.gpus_derived)


def bundle(cpus: float, gpus: float = 0.0, memory: float = 0) -> dict[str, float]:
    """A placement-group bundle: CPUs always, GPUs and memory only when reserved."""
    out = {"CPU": cpus}
    if gpus > 0:
        out["GPU"] = gpus
    if memory > 0:
        out["memory"] = float(memory)
    return out


def fit_window(num_clients: int, client_cpus: float, client_gpus: float = 0.0, gpus_derived: bool = False) -> int:
    """How many of ``num_clients`` client actors train at once.

    On CPUs: as many as the CPUs reserved for them (2 on a 2-core laptop, all of them when each
    has its own CPU); more only time-slice the same cores. With GPU shares the user chose
    (``runtime.client_gpus``): one per GPU slot, and each client actor holds its own
    (client_gpus 0.25 and 4 clients on 1 GPU: 4 train at once). With shares derived only to pack
    the actors onto the GPUs (``client_gpus: null``), as many as the whole GPUs they span
    (17 clients at 1/17 GPU: one at a time), so one GPU never holds 17 sets of activations.
    """
    if client_gpus > 0:
        return max(1, math.ceil(client_gpus * num_clients - 1e-6)) if gpus_derived else max(1, num_clients)
    return max(1, math.ceil(client_cpus * num_clients - 1e-6))


# --------------------------------------------------------------------------- packing
@dataclass
class Node:
    """What one node has free: CPUs, the free share of each of its GPUs, memory in bytes (None:
    not known, not checked). Ray places a fractional GPU share on one GPU, whole ones on free GPUs."""

    cpus: float
    gpus: list[float] = field(default_factory=list)
    memory: float | None = None

    def slots(self, b: dict[str, float]) -> int:
        """How many bundles like ``b`` fit here at once."""
        n = math.floor(self.cpus / b["CPU"] + EPS) if b.get("CPU", 0) > 0 else 10**9
        if b.get("memory", 0) > 0 and self.memory is not None:
            n = min(n, math.floor(self.memory / b["memory"] + EPS))
        g = b.get("GPU", 0.0)
        if g > 0:
            n = min(n, sum(math.floor(f / g + EPS) for f in self.gpus) if g < 1
                    else math.floor(sum(1 for f in self.gpus if f > 1 - EPS) / g + EPS))
        return max(n, 0)

    def take(self, b: dict[str, float]) -> bool:
        """Reserve ``b`` here if it fits (a fractional GPU on the fullest GPU that holds it)."""
        if self.slots(b) < 1:
            return False
        self.cpus -= b.get("CPU", 0.0)
        if self.memory is not None:
            self.memory -= b.get("memory", 0.0)
        g = b.get("GPU", 0.0)
        if 0 < g < 1:
            i = min((i for i, f in enumerate(self.gpus) if f + EPS >= g), key=lambda i: self.gpus[i])
            self.gpus[i] -= g
        elif g >= 1:
            for i in [i for i, f in enumerate(self.gpus) if f > 1 - EPS][:round(g)]:
                self.gpus[i] = 0.0
        return True


def make_nodes(cpus: list[float], gpus: list[float] | None = None, memory: list[float] | None = None) -> list[Node]:
    """Nodes with these CPUs, GPU counts and memory bytes (aligned lists; None: no GPUs / unknown memory)."""
    gpus = list(gpus) if gpus is not None else [0.0] * len(cpus)
    if len(gpus) != len(cpus) or (memory is not None and len(memory) != len(cpus)):
        raise ResourceError(f"node lists differ in length: CPUs {cpus}, GPUs {gpus}, memory {memory}")
    out = []
    for i, (c, g) in enumerate(zip(cpus, gpus)):
        shares = [1.0] * math.floor(g + EPS) + ([g - math.floor(g + EPS)] if g - math.floor(g + EPS) > EPS else [])
        out.append(Node(float(c), shares, None if memory is None else float(memory[i])))
    return out


def _copy(nodes: list[Node]) -> list[Node]:
    return [Node(n.cpus, list(n.gpus), n.memory) for n in nodes]


def client_slots(server: dict[str, float], client: dict[str, float], nodes: list[Node]) -> int:
    """How many ``client`` bundles the nodes hold next to one ``server`` bundle (placed on whichever
    node leaves the most slots), counting CPUs, GPUs and memory together: exact for equal client
    bundles. -1 when no node holds the server bundle."""
    best = -1
    for i in range(len(nodes)):
        rest = _copy(nodes)
        if rest[i].take(server):
            best = max(best, sum(n.slots(client) for n in rest))
    return best


def trial_copies(bundles: list[dict[str, float]], nodes: list[Node]) -> int:
    """How many trials with these bundles the nodes hold at once, CPUs, GPUs and memory together
    (first fit over the nodes, largest first; largest bundle first)."""
    free = sorted(_copy(nodes), key=lambda n: (-n.cpus, -sum(n.gpus)))
    order = sorted(bundles, key=lambda b: (b.get("GPU", 0.0), b.get("CPU", 0.0), b.get("memory", 0.0)), reverse=True)
    copies = 0
    while copies < 10_000:
        trial = _copy(free)
        for b in order:
            if not any(n.take(b) for n in trial):
                return copies
        free, copies = trial, copies + 1
    return copies


# --------------------------------------------------------------------------- memory
@lru_cache(maxsize=64)
def _model_bytes(backbone: str, preset: str, options: str) -> int:
    import torch

    from fedrsu.sceneflow.backbones import build_backbone

    with torch.device("meta"):  # shapes only: no weights are allocated or initialised
        model = build_backbone(backbone, preset, **json.loads(options))
    return sum(t.numel() * t.element_size() for t in model.state_dict().values())


def model_bytes(cfg: ExperimentConfig) -> int:
    """Bytes of the configured model's weights (parameters and buffers, as they cross the wire)."""
    return _model_bytes(cfg.model.backbone, cfg.model.preset, json.dumps(cfg.model.options, sort_keys=True, default=str))


def activation_bytes_per_point(cfg: ExperimentConfig) -> int:
    """:data:`ACTIVATION_KIB_PER_POINT` of the configured backbone and preset, in bytes."""
    key = (cfg.model.backbone, cfg.model.preset)
    if key in ACTIVATION_KIB_PER_POINT and not cfg.model.options:
        return ACTIVATION_KIB_PER_POINT[key] * 1024
    same = [v for (b, _), v in ACTIVATION_KIB_PER_POINT.items() if b == cfg.model.backbone]
    return max(same or ACTIVATION_KIB_PER_POINT.values()) * 1024


def _mib_up(n: float) -> int:
    return int(math.ceil(n / MiB)) * MiB


def estimate_client_memory(cfg: ExperimentConfig, on_gpu: bool = False, training_share: float = 1.0) -> int:
    """Host memory of one client actor: :data:`PROCESS_BYTES` + :data:`CLIENT_WEIGHT_COPIES` x the
    model's bytes + (training on the CPU) ``training_share`` x a step's activations, i.e.
    :func:`activation_bytes_per_point` x ``data.num_points`` x ``train.batch_size``.

    ``training_share``: the share of the trial's clients that train at once (the fit window over
    the clients): an idle actor hands its step's memory back (``release_memory_soon``), so a trial
    needs activations for the clients in the window only, spread here over all client bundles.
    On a GPU the activations live in GPU memory, which Ray does not track."""
    acts = 0.0 if on_gpu else activation_bytes_per_point(cfg) * cfg.data.num_points * cfg.train.batch_size
    return _mib_up(PROCESS_BYTES + CLIENT_WEIGHT_COPIES * model_bytes(cfg) + acts * min(1.0, training_share))


def estimate_server_memory(cfg: ExperimentConfig, num_clients: int) -> int:
    """Host memory of the server actor: the process plus the global weights and two copies per client."""
    return _mib_up(PROCESS_BYTES + (SERVER_WEIGHT_COPIES + 2 * num_clients) * model_bytes(cfg))


def client_memory(cfg: ExperimentConfig, on_gpu: bool, training_share: float = 1.0) -> int:
    """``runtime.client_memory_gb`` in bytes, else :func:`estimate_client_memory`."""
    if cfg.runtime.client_memory_gb is not None:
        return _mib_up(cfg.runtime.client_memory_gb * GiB)
    return estimate_client_memory(cfg, on_gpu, training_share)


# --------------------------------------------------------------------------- derivation
def _check_gpus(cfg: ExperimentConfig, num_clients: int, nodes: list[Node], client_gpus: float) -> None:
    """Errors for GPU requests that no node (or the cluster) can hold."""
    total, largest = sum(sum(n.gpus) for n in nodes), max(sum(n.gpus) for n in nodes)
    rt = cfg.runtime
    if rt.device == "cuda" and total <= 0:
        raise ConfigError("runtime.device", "is 'cuda' but the Ray cluster has no GPUs; use runtime.device=auto "
                                            "(trains on the CPU) or add GPU nodes (ray start --num-gpus N)")
    if rt.device == "cuda" and client_gpus <= 0:
        raise ConfigError("runtime.client_gpus", "is 0 but runtime.device is 'cuda': a client actor without a GPU "
                                                 "share sees no GPU; give it a share (or null) or use runtime.device=auto")
    for key, share in (("runtime.client_gpus", client_gpus), ("runtime.server_gpus", rt.server_gpus)):
        if share > 0 and total <= 0:
            raise ConfigError(key, f"is {share:g} but the Ray cluster has no GPUs; set it to 0 (or null)")
        if share > largest + EPS:
            raise ConfigError(key, f"{share:g} GPUs per actor, but the largest node has {largest:g}; lower {key}")
    needed = rt.server_gpus + client_gpus * num_clients
    if needed > total + 1e-6:
        raise ResourceError(f"a trial needs {needed:g} GPUs ({num_clients} client actors x {client_gpus:g} + server "
                            f"{rt.server_gpus:g}) but the cluster has {total:g}; lower runtime.client_gpus (or null: "
                            "shared automatically)")


def clients_get_gpus(cfg: ExperimentConfig, nodes: list[Node]) -> bool:
    """Whether the client actors get a GPU share: asked for, or (null) any GPU in the cluster
    unless ``runtime.device`` is ``cpu``."""
    if cfg.runtime.client_gpus is not None:
        return cfg.runtime.client_gpus > 0
    return cfg.runtime.device != "cpu" and any(sum(n.gpus) > 0 for n in nodes)


def derive_client_gpus(cfg: ExperimentConfig, num_clients: int, nodes: list[Node], cpus: float) -> float:
    """``runtime.client_gpus``, or (null) the largest share ``1/k`` of a GPU, rounded down to
    :data:`GPU_GRAIN`, with which ``num_clients`` bundles of ``cpus`` CPUs pack into the nodes next
    to the server; 0 with ``device: cpu`` or on a cluster without GPUs."""
    rt = cfg.runtime
    if rt.client_gpus is not None:
        return float(rt.client_gpus)
    if not clients_get_gpus(cfg, nodes):
        return 0.0
    server = bundle(rt.server_cpus, rt.server_gpus)
    share = GPU_GRAIN
    for k in range(1, max(1, num_clients) + 1):
        share = round(math.floor(1 / k / GPU_GRAIN + EPS) * GPU_GRAIN, 4)
        if client_slots(server, bundle(cpus, share), nodes) >= num_clients:
            return share
    return share  # GPUs do not bind at 1/num_clients: the CPU or memory check below says what does


def derive_client_cpus(cfg: ExperimentConfig, num_clients: int, nodes: list[Node], server: dict[str, float],
                       gpus: float) -> float:
    """``runtime.client_cpus``, or (null) the largest share in steps of 0.01 (at most 1) with which
    every client bundle packs next to the server."""
    if cfg.runtime.client_cpus is not None:
        return float(cfg.runtime.client_cpus)
    for c in range(100, round(MIN_CLIENT_CPUS * 100) - 1, -1):
        if client_slots(server, bundle(c / 100, gpus), nodes) >= num_clients:
            return c / 100
    return MIN_CLIENT_CPUS


def _check_memory(cfg: ExperimentConfig, num_clients: int, nodes: list[Node], client_mem: int, server_mem: int) -> None:
    """Errors for memory that no node (or the cluster) can hold; nothing when node memory is unknown."""
    known = [n.memory for n in nodes if n.memory is not None]
    if not known:
        return
    if client_mem > max(known) and cfg.runtime.client_memory_gb is not None:
        raise ConfigError("runtime.client_memory_gb", f"{cfg.runtime.client_memory_gb:g} GiB per client, but the "
                                                      f"largest node has {max(known) / GiB:.1f} GiB; lower it")
    if client_mem > max(known):
        raise ResourceError(f"a client actor needs {client_mem / GiB:.1f} GiB of memory but the largest node has "
                            f"{max(known) / GiB:.1f} GiB; lower train.batch_size or data.num_points, train on GPUs "
                            "(runtime.client_gpus), or set runtime.client_memory_gb")
    needed, total = server_mem + client_mem * num_clients, sum(known)
    if needed > total:
        raise ResourceError(f"a trial needs {needed / GiB:.1f} GiB of memory ({num_clients} client actors x "
                            f"{client_mem / GiB:.1f} GiB + server {server_mem / GiB:.1f} GiB) but the cluster has "
                            f"{total / GiB:.1f} GiB; lower runtime.client_memory_gb, train.batch_size or data.num_points")


def _describe_nodes(cpus: list[float], gpus: list[float] | None, memory: list[float] | None) -> str:
    text = f"nodes with {cpus} CPUs"
    if gpus is not None and any(g > 0 for g in gpus):
        text += f", {list(gpus)} GPUs"
    if memory is not None:
        text += f", [{', '.join(f'{m / GiB:.1f}' for m in memory)}] GiB"
    return text


def derive_resources(cfg: ExperimentConfig, num_clients: int, node_cpus: list[float],
                     node_gpus: list[float] | None = None, node_memory: list[float] | None = None) -> TrialResources:
    """Bundle sizes of one trial on a cluster whose nodes have ``node_cpus`` CPUs, ``node_gpus`` GPUs
    (None: a CPU cluster) and ``node_memory`` bytes of memory (None: not checked, e.g. a dry run).

    Raises before anything starts when the bundles can never be placed: a client larger than
    every node, more CPUs, GPUs or memory than the cluster has, bundles that do not pack into
    the nodes, or ``runtime.device: cuda`` on a cluster without GPUs.
    """
    if not node_cpus or max(node_cpus) <= 0:
        raise ResourceError("the Ray cluster reports no CPUs")
    nodes = make_nodes(node_cpus, node_gpus, node_memory)
    rt = cfg.runtime
    largest, total = max(node_cpus), sum(node_cpus)
    if rt.client_cpus is not None and rt.client_cpus > largest:
        raise ConfigError("runtime.client_cpus", f"{rt.client_cpus} CPUs per client, but the largest node has {largest:g}")
    # the shares first (CPUs and GPUs packed together), then the memory they imply, then the checks
    gpus = derive_client_gpus(cfg, num_clients, nodes, rt.client_cpus or MIN_CLIENT_CPUS)
    _check_gpus(cfg, num_clients, nodes, gpus)
    client = derive_client_cpus(cfg, num_clients, nodes, bundle(rt.server_cpus, rt.server_gpus), gpus)
    window = min(num_clients, rt.max_concurrent_fits or fit_window(num_clients, client, gpus, rt.client_gpus is None))
    cmem = client_memory(cfg, on_gpu=gpus > 0, training_share=window / max(1, num_clients))
    smem = estimate_server_memory(cfg, num_clients)
    _check_memory(cfg, num_clients, nodes, cmem, smem)
    server = bundle(rt.server_cpus, rt.server_gpus, smem)
    needed = rt.server_cpus + client * num_clients
    if needed > total + 1e-9:
        raise ResourceError(
            f"a trial needs {needed:g} CPUs ({num_clients} client actors x {client:g} + server {rt.server_cpus:g}) "
            f"but the cluster has {total:g}; lower runtime.client_cpus or the number of clients"
        )
    slots = client_slots(server, bundle(client, gpus, cmem), nodes)
    if slots < num_clients <= client_slots(bundle(rt.server_cpus, rt.server_gpus), bundle(client, gpus), nodes):
        raise ResourceError(
            f"{num_clients} client bundles of {cmem / GiB:.2f} GiB and a server bundle of {smem / GiB:.2f} GiB do not "
            f"fit into the memory of {_describe_nodes(node_cpus, node_gpus, node_memory)} (room for {max(slots, 0)} "
            "clients); " + ("lower runtime.client_memory_gb" if rt.client_memory_gb is not None else
                            "lower train.batch_size or data.num_points, or set runtime.client_memory_gb")
        )
    if slots < num_clients:
        gpu_part = f" and {gpus:g} GPU" if gpus > 0 else ""
        raise ResourceError(
            f"{num_clients} client bundles of {client:g} CPU{gpu_part} and a server bundle of {rt.server_cpus:g} CPU "
            f"do not fit into {_describe_nodes(node_cpus, node_gpus, node_memory)} (room for {max(slots, 0)} clients); "
            f"lower runtime.client_cpus" + (" or runtime.client_gpus" if gpus > 0 else "")
        )
    threads = rt.torch_threads or max(1, int(client))
    return TrialResources(server_cpus=rt.server_cpus, client_cpus=client, num_clients=num_clients, torch_threads=threads,
                          strategy=rt.placement.upper(), client_gpus=gpus, server_gpus=rt.server_gpus,
                          client_memory=cmem, server_memory=smem, model_bytes=model_bytes(cfg),
                          gpus_derived=rt.client_gpus is None and gpus > 0)
