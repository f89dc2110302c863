"""Simulated stragglers: deadline, over-selection and partial work on hand-set latencies."""
import numpy as np
import pytest

from fedrsu.fl.algorithms import build_algorithm
from fedrsu.config import ConfigError, TrainConfig, config_from_dict
from fedrsu.fl.quadratic import QuadraticFederation, QuadraticTask
from fedrsu.config.stragglers import LatencyProfile, StragglerConfig
from fedrsu.fl.stragglers import client_timing, plan_round

FAST, SLOW, OFF = "dair_v2x/yizhuang02", "dair_v2x/yizhuang06", "dair_v2x/yizhuang08"
MB = 1_000_000  # bytes of the model, both ways
PROFILES = {
    "fast": LatencyProfile(step_s=1.0, down_mbps=8.0, up_mbps=8.0),  # 1 s down, 1 s up
    "slow": LatencyProfile(step_s=4.0, down_mbps=8.0, up_mbps=8.0),
    "off": LatencyProfile(availability=0.0),
}
ASSIGN = {FAST: "fast", SLOW: "slow", OFF: "off"}


def cfg(policy, **kw):
    return StragglerConfig(policy=policy, profiles=PROFILES, assign=ASSIGN, **kw)


def plan(c, clients, steps=5, keep=None):
    return plan_round(c, 0, 0, clients, {x: steps for x in clients}, {x: MB for x in clients}, {x: MB for x in clients},
                      keep=keep or len(clients))


def test_timing_is_comm_plus_compute():
    t = client_timing(cfg("none"), 0, 0, SLOW, 5, MB, MB)
    assert (t.down_s, t.compute_s, t.up_s, t.total_s) == pytest.approx((1.0, 20.0, 1.0, 22.0))


def test_no_policy_trains_every_available_client_fully():
    p = plan(cfg("none"), [FAST, SLOW, OFF])
    assert p.train == {FAST: None, SLOW: None}
    assert p.dropped == {OFF: "unavailable in round 0"}
    assert p.arrival_s == pytest.approx({FAST: 7.0, SLOW: 22.0}) and p.duration_s == pytest.approx(22.0)


def test_deadline_drops_late_clients_before_they_train():
    p = plan(cfg("deadline", deadline_s=10.0), [FAST, SLOW])
    assert p.train == {FAST: None}
    assert p.dropped[SLOW].startswith("past deadline: would finish at 22.00 s > 10 s")
    assert p.duration_s == 10.0  # the server waited until the deadline


def test_overselection_keeps_the_first_k_to_finish():
    p = plan(cfg("overselect"), [SLOW, FAST, OFF], keep=1)
    assert p.train == {FAST: None}
    assert "over-selected" in p.dropped[SLOW] and "unavailable" in p.dropped[OFF]
    assert p.duration_s == pytest.approx(7.0)


def test_partial_work_fits_the_deadline():
    p = plan(cfg("partial", deadline_s=10.0), [FAST, SLOW], steps=5)
    assert p.train == {FAST: None, SLOW: 2}  # (10 - 1 - 1) / 4 s per mini-batch
    assert p.partial == {SLOW: 2} and p.arrival_s[SLOW] == pytest.approx(10.0)
    assert plan(cfg("partial", deadline_s=5.0), [FAST, SLOW], steps=5).train == {FAST: 3}
    p = plan(cfg("partial", deadline_s=5.0, min_steps=4), [FAST, SLOW], steps=5)
    assert p.train == {} and "partial work: 0 mini-batches" in p.dropped[SLOW] and "partial work: 3" in p.dropped[FAST]


def test_availability_and_jitter_are_seeded():
    c = StragglerConfig(profiles={"flaky": LatencyProfile(availability=0.5, jitter=0.5)}, default_profile="flaky")
    draws = [client_timing(c, 7, r, FAST, 3, MB, MB) for r in range(40)]
    assert draws == [client_timing(c, 7, r, FAST, 3, MB, MB) for r in range(40)]
    assert 5 < sum(d.available for d in draws) < 35
    assert len({round(d.compute_s, 6) for d in draws}) > 30
    assert draws != [client_timing(c, 8, r, FAST, 3, MB, MB) for r in range(40)]


def test_round_loop_records_who_was_dropped_and_why():
    tasks = {c: QuadraticTask(np.ones(1), np.full(1, 1.0), 1, 5) for c in (FAST, SLOW, OFF)}
    fed = QuadraticFederation(tasks, build_algorithm("fedavg"), TrainConfig(optimizer="sgd", lr=0.1, batch_size=1))
    trained = []
    real_fit = fed.executor.fit
    fed.executor.fit = lambda r, ids, dist, steps: trained.append((list(ids), dict(steps))) or real_fit(r, ids, dist, steps)
    rec = fed.run(1, stragglers=cfg("partial", deadline_s=3.0 + 2 * 1e-6))[0]  # tiny model: comm ~ 1e-6 s
    assert trained == [([FAST], {FAST: 2})]  # neither the unavailable nor the hopeless client trains
    assert rec.sampled == [FAST, SLOW, OFF] and rec.dropped[OFF] == "unavailable in round 0"
    assert rec.partial == {FAST: 2} and rec.client_steps[FAST] == 2 and "partial work: 0" in rec.dropped[SLOW]
    assert rec.arrived == [FAST] and rec.sim_clock_s == pytest.approx(rec.sim_duration_s)


def test_a_round_nobody_can_attend_keeps_the_model():
    tasks = {OFF: QuadraticTask(np.ones(1), np.full(1, 1.0), 1, 1)}
    fed = QuadraticFederation(tasks, build_algorithm("fedavg"), TrainConfig(optimizer="sgd", lr=0.1, batch_size=1))
    rec = fed.run(1, stragglers=cfg("none"))[0]
    assert rec.arrived == [] and fed.x[0] == 0.0 and fed.state.round == 1


def test_fednova_normalises_partial_work_of_stragglers():
    # a slow RSU completes 1 of 10 local steps before the deadline; FedAvg leans to the fast one
    tasks = {FAST: QuadraticTask(np.ones(1), np.full(1, 10.0), 1, 10), SLOW: QuadraticTask(np.ones(1), np.zeros(1), 1, 10)}
    strag = StragglerConfig(policy="partial", deadline_s=10.5, profiles={"fast": LatencyProfile(step_s=1.0),
                                                                         "slow": LatencyProfile(step_s=10.0)},
                            assign={FAST: "fast", SLOW: "slow"})
    train = TrainConfig(optimizer="sgd", lr=0.01, batch_size=1)
    out = {}
    for name in ("fedavg", "fednova"):
        fed = QuadraticFederation(tasks, build_algorithm(name), train)
        recs = fed.run(400, stragglers=strag)
        assert recs[-1].partial == {SLOW: 1}
        out[name] = fed.x[0]
    assert out["fedavg"] > 8.5 and abs(out["fednova"] - 5.0) < 0.2


def test_config_errors_name_the_key():
    base = {"data": {"clients": [FAST]}}

    def key_of(stragglers):
        with pytest.raises(ConfigError) as err:
            config_from_dict({**base, "fl": {"stragglers": stragglers}})
        return err.value.key

    assert key_of({"policy": "deadline"}) == "fl.stragglers.deadline_s"
    assert key_of({"policy": "soon"}) == "fl.stragglers.policy"
    assert key_of({"assign": {FAST: "moon"}}) == f"fl.stragglers.assign.{FAST}"
    assert key_of({"assign": {"nowhere/rsu9": "urban"}}) == "fl.stragglers.assign"
    assert key_of({"profiles": {"x": {"availability": 1.5}}}) == "fl.stragglers.profiles.x.availability"
    assert key_of({"profiles": {"x": {"step_s": "fast"}}}) == "fl.stragglers.profiles.x.step_s"
    assert key_of({"overselect": 0.9}) == "fl.stragglers.overselect"
    ok = config_from_dict({**base, "fl": {"stragglers": {"policy": "overselect", "assign": {FAST: "rural"}}}})
    assert ok.fl.stragglers.profile(FAST).availability == 0.8
