"""``actors.launch.local_server(executor_class=...)`` starts the client actors early (before the initial model is
built) as the executor class's own ``actor_class``: a RayExecutor subclass that only names another actor class
(bench/tools/actor_reuse.py's reconfigurable actors) gets actors of that class, not the production one."""
import sys

import ray
import ray.cloudpickle

from actors.client_actor import ClientHostProcess
from actors.launch import local_server
from actors.ray_executor import RayExecutor
from conftest import tiny_config

ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])


class TaggedProcess(ClientHostProcess):
    def tag(self) -> str:
        return "tagged"


class TaggedExecutor(RayExecutor):
    actor_class = ray.remote(TaggedProcess)


def test_early_client_actors_are_the_executor_classs_actor_class(ray_local):
    cfg = tiny_config(data={"clients": ["dair_v2x/yizhuang02", "ips300/PC1"], "unseen_clients": [], "num_points": 64},
                      train={"max_local_steps": 1, "batch_size": 2}, eval={"max_pairs": 2, "batch_size": 2},
                      fl={"algorithm": "fedavg", "rounds": 1})
    with local_server(cfg, executor_class=TaggedExecutor) as exp:
        hosts = exp.executor.hosts
        assert len(hosts) == 2
        assert ray.get([h.tag.remote() for h in hosts], timeout=120) == ["tagged", "tagged"]
        exp.step()
        assert exp.state.round == 1
