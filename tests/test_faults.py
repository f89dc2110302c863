"""Real faults on the Ray runtime: a client actor process dies mid-round, every client dies, a
client misses the wall-clock round deadline and its work is cancelled.

The deadline tests never depend on the machine's speed: the late client waits (interruptibly) a whole deadline
before each of its mini-batches, so it is late however fast the machine is (and done by itself soon after, were a
cancel missed), and the deadline is derived from a round of the same clients timed on this machine just before
(:func:`deadline_for`), so the punctual client meets it however loaded the machine is."""
import math
import time

import numpy as np
import pytest

from fedrsu.fl.round import AllClientsFailed

from conftest import tiny_config

pytestmark = pytest.mark.slow

FAST, SLOW = "dair_v2x/yizhuang02", "ips300/PC1"


def small(**sections):
    base = {"data": {"clients": [FAST, SLOW], "unseen_clients": [], "num_points": 64},
            "train": {"max_local_steps": 2, "batch_size": 2}, "eval": {"max_pairs": 1, "batch_size": 1}}
    for k, v in sections.items():
        base[k] = {**base.get(k, {}), **v}
    return tiny_config(**base)


def personal(states, cid):
    return states[cid]["state"]["personal"]


DEADLINE_MARGIN, DEADLINE_FLOOR_S = 4.0, 6.0


def deadline_for(runtime: dict) -> float:
    """A round deadline the punctual client meets on this machine now: ``DEADLINE_MARGIN`` times the wall time of
    a first round of the same clients and actors (no delay, no deadline), whole seconds, at least ``DEADLINE_FLOOR_S``."""
    from actors.launch import local_server

    with local_server(small(fl={"algorithm": "ditto", "rounds": 1}, runtime=runtime)) as exp:
        t0 = time.monotonic()
        exp.step()
        took = time.monotonic() - t0
    return float(max(DEADLINE_FLOOR_S, math.ceil(DEADLINE_MARGIN * took)))


def late(deadline_s: float) -> str:
    return f"late: no update within the {deadline_s:g} s round deadline (cancelled)"


def test_actor_death_mid_round_costs_that_update_only_and_the_actor_is_restored(ray_local):
    from actors.launch import local_server

    cfg = small(fl={"algorithm": "ditto", "rounds": 3}, runtime={"inject": {"crash": {SLOW: [1]}}})
    with local_server(cfg) as exp:
        ex = exp.executor
        pid_before = ex.info[SLOW]["pid"]
        exp.step()
        ckpt = exp.checkpoint()  # the restore point of a restarted actor
        exp.step()
        rec = exp.last_record
        assert rec.round == 1 and rec.sampled == [FAST, SLOW] and rec.arrived == [FAST]
        assert rec.dropped[SLOW].startswith("actor died"), rec.dropped
        assert rec.client_bytes_up == {FAST: rec.bytes_up} and set(rec.client_bytes_down) == {FAST, SLOW}
        assert ex.restores == [SLOW]
        states = ex.get_client_states()
        # the restarted client came back with its checkpointed personal model; the other one trained on
        for k, v in personal(ckpt["clients"], SLOW).items():
            assert np.array_equal(personal(states, SLOW)[k], v), k
        assert any(not np.array_equal(personal(states, FAST)[k], v) for k, v in personal(ckpt["clients"], FAST).items())
        info = ex.refresh_info()[SLOW]
        assert info["restarted"] and info["pid"] != pid_before
        exp.step()
        assert exp.last_record.arrived == [FAST, SLOW] and exp.last_record.dropped == {}
        assert exp.done and [h["round"] for h in exp.history] == [0, 1, 2]
        assert [h["participation/arrived"] for h in exp.history] == [2, 1, 2]


def test_killing_an_actor_that_hosts_several_clients_costs_that_round_only_their_updates(ray_local):
    from actors.launch import local_server

    clients = [FAST, SLOW, "dair_v2x/yizhuang06", "dair_v2x/yizhuang08"]
    cfg = small(data={"clients": clients}, fl={"algorithm": "ditto", "rounds": 3},
                # both clients of the first actor crash it in round 1 (whichever of them it runs first): the
                # other one's fit then meets a dead or restarting actor
                runtime={"clients_per_actor": 2, "inject": {"crash": {FAST: [1], "dair_v2x/yizhuang06": [1]}}})
    with local_server(cfg) as exp:
        ex = exp.executor
        hosted = [[s.client_id for s in group] for group in ex.host_specs]
        assert hosted == [[FAST, "dair_v2x/yizhuang06"], [SLOW, "dair_v2x/yizhuang08"]]  # round-robin
        exp.step()
        ckpt = exp.checkpoint()
        exp.step()  # the first actor dies in a fit: both clients it hosts lose their update, the others' arrive
        rec = exp.last_record
        assert sorted(rec.arrived) == sorted(hosted[1])
        assert set(rec.dropped) == set(hosted[0]) and all(r.startswith("actor died") for r in rec.dropped.values())
        assert sorted(ex.restores) == sorted(hosted[0])  # both came back with their checkpointed state
        states = ex.get_client_states()
        for cid in hosted[0]:
            for k, v in personal(ckpt["clients"], cid).items():
                assert np.array_equal(personal(states, cid)[k], v), (cid, k)
        exp.step()
        assert sorted(exp.last_record.arrived) == sorted(clients) and exp.last_record.dropped == {}
        assert [h["participation/arrived"] for h in exp.history] == [4, 2, 4]


def test_a_round_where_every_client_dies_stops_the_run_and_keeps_the_checkpoint(ray_local):
    from actors.launch import local_server

    cfg = small(fl={"algorithm": "fedavg", "rounds": 3}, runtime={"inject": {"crash": {FAST: [1], SLOW: [1]}}})
    with local_server(cfg) as exp:
        exp.step()
        ckpt = exp.checkpoint()
        with pytest.raises(AllClientsFailed, match="round 1: every client asked to train failed") as err:
            exp.step()
        assert FAST in str(err.value) and SLOW in str(err.value) and "actor died" in str(err.value)
        after = exp.checkpoint()
        assert after["round"] == ckpt["round"] == 1 and len(after["history"]) == 1
        for k, v in ckpt["params"].items():
            assert np.array_equal(after["params"][k], v), k
        exp.restore(after)  # the kept checkpoint restores into the same (restarted) actors


def test_late_client_is_cancelled_at_the_round_deadline_and_rolled_back(ray_local):
    from actors.launch import local_server

    deadline = deadline_for({})
    cfg = small(fl={"algorithm": "ditto", "rounds": 2},
                runtime={"round_timeout_s": deadline, "inject": {"delay_s": {SLOW: deadline}}})
    with local_server(cfg) as exp:
        before = exp.executor.get_client_states()
        exp.step()
        rec = exp.last_record
        assert rec.arrived == [FAST]
        assert rec.dropped == {SLOW: late(deadline)}
        exp.executor.wait_idle()
        states = exp.executor.get_client_states()
        assert "personal" not in states[SLOW]["state"] and "personal" in states[FAST]["state"]
        assert before[SLOW]["state"] == {}
        exp.step()
        assert exp.last_record.dropped.keys() == {SLOW} and exp.done


def test_a_client_whose_data_cannot_load_stops_the_run_before_it_starts(ray_local, tmp_path):
    from actors.launch import local_server
    from actors.ray_executor import ClientStartError

    cfg = small(data={"source": "shards", "shard_dir": str(tmp_path)}, fl={"rounds": 1})
    with pytest.raises(ClientStartError, match="client actors failed to start") as err:
        with local_server(cfg):
            pass
    assert FAST in str(err.value) and SLOW in str(err.value) and str(tmp_path) in str(err.value)


def test_hosted_clients_miss_the_deadline_and_resume_from_a_checkpoint_in_fresh_actors(ray_local):
    """Two clients on one actor that keeps one built at a time: the slow one misses the real round deadline
    and is rolled back; a checkpoint taken then restores into new actors and the run continues exactly as
    one that was never interrupted."""
    from actors.launch import local_server

    hosted = {"clients_per_actor": 2, "live_clients_per_actor": 1}
    deadline = deadline_for(hosted)
    cfg = small(fl={"algorithm": "ditto", "rounds": 3},
                runtime={**hosted, "round_timeout_s": deadline, "inject": {"delay_s": {SLOW: deadline}}})
    with local_server(cfg) as exp:
        assert len(exp.executor.hosts) == 1 and not exp.executor.preload
        exp.step()
        assert exp.last_record.arrived == [FAST] and exp.last_record.dropped == {SLOW: late(deadline)}
        exp.executor.wait_idle()
        ckpt = exp.checkpoint()
        assert "personal" in ckpt["clients"][FAST]["state"] and "personal" not in ckpt["clients"][SLOW]["state"]
    steady = small(fl={"algorithm": "ditto", "rounds": 3}, runtime=hosted)  # no delay: both arrive from round 1
    with local_server(steady) as exp:
        exp.restore(ckpt)
        exp.run()
        resumed = exp.state.params
    with local_server(steady) as exp:
        exp.restore(ckpt)
        exp.step()
        again = exp.checkpoint()
    with local_server(steady) as exp:
        exp.restore(again)
        exp.run()
        for k, v in resumed.items():
            np.testing.assert_allclose(exp.state.params[k], v, rtol=1e-6, atol=1e-7, err_msg=k)
