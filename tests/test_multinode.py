"""Multi-node: a three-node Ray cluster on this machine (``ray.cluster_utils.Cluster``). The
client actors spread over the nodes; a node is removed while the run is in progress, its
clients lose that round's update, come back on the surviving nodes restored from the last
checkpoint, and the run finishes every round.

The cluster runs in a child process (this file run as a script), so it never meets the
single-node Ray of the other tests.
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.cluster]

CLIENTS = ["dair_v2x/yizhuang02", "dair_v2x/yizhuang06", "ips300/PC1"]
UNSEEN = ["campus/rsu1"]
NODE_STORE = 100 * 1024**2


def run_on_cluster(out: Path) -> None:
    import ray
    from ray.cluster_utils import Cluster

    from actors.launch import local_server
    from conftest import tiny_config

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "object_store_memory": NODE_STORE})
    workers = [cluster.add_node(num_cpus=2, object_store_memory=NODE_STORE) for _ in range(2)]
    cluster.wait_for_nodes()
    ray.init(address=cluster.address, log_to_driver=False)
    cfg = tiny_config(data={"clients": CLIENTS, "unseen_clients": UNSEEN, "num_points": 64},
                      train={"max_local_steps": 1, "batch_size": 2}, eval={"max_pairs": 1, "batch_size": 1},
                      fl={"algorithm": "fedavg", "rounds": 3}, runtime={"placement": "spread", "client_cpus": 0.5})
    report = {"workers": [w.node_id for w in workers], "head": cluster.head_node.node_id}
    try:
        with local_server(cfg) as exp:
            report["nodes_before"] = {c: i["node_id"] for c, i in exp.executor.info.items()}
            exp.step()
            exp.checkpoint()
            on = {w.node_id: [c for c, n in report["nodes_before"].items() if n == w.node_id] for w in workers}
            victim = max(workers, key=lambda w: len(set(on[w.node_id]) & set(CLIENTS)))
            report["victim"], report["victim_clients"] = victim.node_id, on[victim.node_id]
            cluster.remove_node(victim)
            exp.step()
            report["round1"] = {"arrived": exp.last_record.arrived, "dropped": exp.last_record.dropped}
            exp.checkpoint()
            exp.step()
            report["round2"] = {"arrived": exp.last_record.arrived, "dropped": exp.last_record.dropped}
            report["nodes_after"] = {c: i["node_id"] for c, i in exp.executor.refresh_info().items()}
            report["restarted"] = sorted(c for c, i in exp.executor.info.items() if i["restarted"])
            report["restores"] = exp.executor.restores
            report["rounds"] = [h["round"] for h in exp.history]
            report["seen_epe3d"] = exp.history[-1]["seen/epe3d"]
    finally:
        ray.shutdown()
        cluster.shutdown()
    out.write_text(json.dumps(report))


def test_clients_spread_over_nodes_and_the_run_survives_a_removed_node(tmp_path):
    out = tmp_path / "report.json"
    from actors.local_ray import loopback_env

    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", **loopback_env()}  # every node on 127.0.0.1
    env.pop("RAY_ADDRESS", None)
    proc = subprocess.run([sys.executable, __file__, str(out)], capture_output=True, text=True, timeout=1200, env=env,
                          cwd=Path(__file__).parent)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-5000:]
    rep = json.loads(out.read_text())
    assert len(set(rep["nodes_before"].values())) == 3  # spread: every node hosts client actors
    victims = set(rep["victim_clients"])
    trained = victims & set(CLIENTS)
    assert trained and set(rep["round1"]["dropped"]) == trained
    assert all(why.startswith("actor") for why in rep["round1"]["dropped"].values()), rep["round1"]
    assert sorted(rep["round1"]["arrived"]) == sorted(set(CLIENTS) - trained)
    assert rep["round2"]["arrived"] == CLIENTS and rep["round2"]["dropped"] == {}
    assert rep["rounds"] == [0, 1, 2] and rep["seen_epe3d"] > 0
    assert rep["victim"] not in set(rep["nodes_after"].values())  # everyone now runs on the surviving nodes
    assert set(rep["restarted"]) == victims and set(rep["restores"]) == victims


if __name__ == "__main__":
    run_on_cluster(Path(sys.argv[1]))
