"""Asynchronous FL (fl.mode: async): FedBuff / FedAsync on the simulated clock (fedrsu.fl.asynchronous).

Known answers on the quadratic task (async with a cohort-sized buffer and equal speeds is synchronous FedAvg;
a hand-computed three-client event order with staleness weights), the config's refusals, an exact resume
from a checkpoint, the event clock's determinism, and on Ray: the in-process weights with one and with
several clients per actor, and a killed actor that loses only its in-flight update."""
from __future__ import annotations

import numpy as np
import pytest

from fedrsu.common import tracking_schema as S
from fedrsu.config import ConfigError, TrainConfig
from fedrsu.config.async_fl import AsyncConfig
from fedrsu.config.stragglers import LatencyProfile, StragglerConfig
from fedrsu.fl.algorithms import build_algorithm
from fedrsu.fl.asynchronous import AsyncClock, AsyncServer
from fedrsu.fl.quadratic import QuadraticFederation, QuadraticTask

from conftest import tiny_config

SGD = TrainConfig(optimizer="sgd", lr=0.1, batch_size=1, local_epochs=1.0)
FAST_LINK = {"down_mbps": 1e6, "up_mbps": 1e6}  # transfers take ~1e-11 simulated seconds


def cid(i: int) -> str:
    return f"pop/{i:05d}"  # population ids: the straggler config checks client ids


def federation(n: int = 3, optima=None, seed: int = 0) -> QuadraticFederation:
    optima = optima or [float(2 ** i) for i in range(n)]
    tasks = {cid(i): QuadraticTask(np.ones(1), np.array([optima[i]])) for i in range(n)}
    return QuadraticFederation(tasks, build_algorithm("fedavg"), SGD, seed=seed)


def async_server(fed: QuadraticFederation, strag: StragglerConfig | None = None, **cfg) -> AsyncServer:
    return AsyncServer(AsyncConfig(**cfg), strag or StragglerConfig(), list(fed.tasks), fed.seed, fed.algorithm,
                       fed.executor, fed.state)


# --------------------------------------------------------------------------- known answers
def test_a_cohort_sized_buffer_of_equally_fast_clients_is_synchronous_fedavg():
    rng = np.random.default_rng(0)
    tasks = {cid(i): QuadraticTask(rng.uniform(0.5, 2.0, 4), rng.normal(0, 2, 4), num_samples=i + 1, steps_per_epoch=2)
             for i in range(4)}
    sync = QuadraticFederation(tasks, build_algorithm("fedavg"), SGD, seed=3)
    fed = QuadraticFederation(tasks, build_algorithm("fedavg"), SGD, seed=3)
    sync.run(3)
    server = async_server(fed, buffer_size=4, concurrency=4)
    records = [server.step(fed.state) for _ in range(3)]
    assert fed.state.round == 3 and all(sorted(r.arrived) == sorted(tasks) for r in records)
    assert all(r.staleness == [0, 0, 0, 0] for r in records)
    for k, v in sync.state.params.items():
        np.testing.assert_allclose(fed.state.params[k], v, rtol=1e-6, atol=1e-7, err_msg=k)


def test_a_hand_computed_event_order_with_polynomial_staleness_weights():
    """K = 1 (FedAsync), three clients at 1, 2.5 and 4.2 simulated s per step, one step each, w(s) = 1 / (1 + s).

    Arrivals: c0 at 1 (from v0), c0 at 2 (from v1), c1 at 2.5 (from v0, 2 steps stale), c0 at 3 (from v2, 1 stale).
    One SGD step of f_i = (x - b_i)^2 / 2 at lr 0.1 is x -> x - 0.1 (x - b_i); b = (1, 2, 4)."""
    fed = federation(optima=[1.0, 2.0, 4.0])
    speeds = {cid(0): 1.0, cid(1): 2.5, cid(2): 4.2}
    strag = StragglerConfig(profiles={c: LatencyProfile(step_s=s, **FAST_LINK) for c, s in speeds.items()},
                            assign={c: c for c in speeds})
    server = async_server(fed, strag, buffer_size=1, concurrency=3, staleness="polynomial", staleness_a=1.0)
    sgd = lambda x, b: x - 0.1 * (x - b)  # noqa: E731
    v0 = 0.0
    v1 = sgd(v0, 1.0)
    v2 = sgd(v1, 1.0)
    v3 = v2 + (sgd(v0, 2.0) - v0) / 3  # c1 trained from v0, two server steps ago
    v4 = v3 + (sgd(v2, 1.0) - v2) / 2  # c0 trained from v2, one step ago
    got, arrivals = [], []
    for _ in range(4):
        rec = server.step(fed.state)
        got.append(float(fed.state.params["body.w"][0]))
        arrivals.append((rec.arrived, rec.staleness))
    assert arrivals == [([cid(0)], [0]), ([cid(0)], [0]), ([cid(1)], [2]), ([cid(0)], [1])]
    np.testing.assert_allclose(got, [v1, v2, v3, v4], rtol=1e-6)
    assert server.clock.clock_s == pytest.approx(3.0, abs=1e-6)


def test_updates_past_max_staleness_are_dropped_and_listed_not_counted():
    from fedrsu.fl.round import ClientFailures

    fed = federation()
    speeds = {cid(0): 1.0, cid(1): 1.1, cid(2): 9.0}
    strag = StragglerConfig(profiles={c: LatencyProfile(step_s=s, **FAST_LINK) for c, s in speeds.items()},
                            assign={c: c for c in speeds})
    server = async_server(fed, strag, buffer_size=1, concurrency=3, max_staleness=2)
    tally = ClientFailures(0.0, 100)
    records = [server.step(fed.state, tally) for _ in range(20)]  # the slow one arrives at 9 s, ~16 steps late
    slow = cid(2)
    stale = [(r.round, r.dropped[slow]) for r in records if slow in r.dropped]
    assert stale and all(why.startswith("stale: ") for _, why in stale)
    assert all(r.causes.get(slow) == S.CAUSE_STALE for r in records if slow in r.dropped)
    rows = {r["client"]: r for r in tally.rows()}
    assert rows[slow]["failed"] == 0 and "stale" in rows[slow]["last_reason"]  # listed, never a failure
    assert max(s for r in records for s in r.staleness) <= 2
    assert sum(1 for d in tally.drop_rows() if d["cause"] == S.CAUSE_STALE) == len(stale)


def test_the_staleness_functions():
    cfg = AsyncConfig
    assert [cfg(staleness="constant").weight(s) for s in (0, 5)] == [1.0, 1.0]
    assert cfg(staleness="polynomial", staleness_a=0.5).weight(3) == pytest.approx(0.5)
    assert cfg(staleness="sqrt").weight(8) == pytest.approx(1 / 3)
    hinge = cfg(staleness="hinge", staleness_a=2.0, staleness_b=1.0)
    assert [hinge.weight(s) for s in (0, 1, 2, 3)] == pytest.approx([1.0, 1.0, 1 / 3, 1 / 5])
    assert all(cfg(staleness=f).weight(0) == 1.0 for f in ("constant", "polynomial", "hinge", "sqrt"))


# --------------------------------------------------------------------------- the clock
def test_the_clock_depends_on_the_seed_only_and_round_trips_through_its_state():
    strag = StragglerConfig(profiles={"slow": LatencyProfile(step_s=3.0, jitter=0.3, availability=0.7)},
                            assign={f"pop/{i:05d}": "slow" for i in range(0, 50, 3)})
    ids = [f"pop/{i:05d}" for i in range(50)]

    def run(clock, n):
        out = []
        for _ in range(n):
            clock.fill(0)
            f = clock.pop()
            out.append((f.client, f.key, round(f.finish_s, 9)))
        return out

    make = lambda: AsyncClock(strag, ids, 10, 7, lambda c: 4, 1000)  # noqa: E731
    a, b = make(), make()
    first = run(a, 40)
    assert first == run(b, 40)
    state = a.state_dict()
    c = make()
    c.load_state(state)
    assert run(a, 30) == run(c, 30)
    assert run(make(), 40) != run(AsyncClock(strag, ids, 10, 8, lambda c: 4, 1000), 40)


# --------------------------------------------------------------------------- config
def test_async_settings_load_under_fl_async_and_bad_combinations_name_their_key():
    cfg = tiny_config(fl={"mode": "async", "async": {"buffer_size": 2, "concurrency": 3, "staleness": "sqrt"}})
    assert cfg.fl.async_.buffer_size == 2 and cfg.to_dict()["fl"]["async"]["staleness"] == "sqrt"
    assert cfg.with_overrides({"fl.async.buffer_size": 1}).fl.async_.buffer_size == 1
    with pytest.raises(ConfigError, match=r"fl\.async\.buffer_size"):
        tiny_config(fl={"mode": "async", "async": {"buffer_size": 0}})
    with pytest.raises(ConfigError, match=r"fl\.async\.staleness"):
        tiny_config(fl={"async": {"staleness": "linear"}})
    with pytest.raises(ConfigError, match=r"fl\.mode.*fl\.privacy"):
        tiny_config(fl={"mode": "async", "privacy": {"secagg": {"enabled": True}}})
    with pytest.raises(ConfigError, match=r"fl\.participation"):
        tiny_config(fl={"mode": "async", "participation": 0.5})
    with pytest.raises(ConfigError, match=r"fl\.stragglers\.policy"):
        tiny_config(fl={"mode": "async", "stragglers": {"policy": "overselect"}})


@pytest.mark.parametrize("algorithm", ["scaffold", "fednova", "feddyn", "pfedgraph", "local", "central"])
def test_algorithms_that_need_a_round_are_refused_in_async_mode(algorithm, tmp_path):
    from fedrsu.runs.grid import load_grid
    from fedrsu.runs.in_process import in_process_experiment

    cfg = tiny_config(fl={"mode": "async", "algorithm": algorithm})
    with pytest.raises(ConfigError, match=rf"fl\.mode.*'{algorithm}'"):
        in_process_experiment(cfg)
    from conftest import write_grid

    with pytest.raises(ConfigError, match=r"fl\.mode"):
        load_grid(write_grid(tmp_path / "g.yaml", {"fl.algorithm": [algorithm]}, fl={"mode": "async"}))


def test_the_async_grid_puts_sync_policies_against_fedbuff_and_fedasync():
    from fedrsu.runs.grid import load_grid

    trials = load_grid("sweeps/async.yaml").trials()
    kinds = sorted({(t.config.fl.mode, t.config.fl.stragglers.policy, t.config.fl.async_.buffer_size) for t in trials})
    assert kinds == [("async", "none", 1), ("async", "none", 3), ("async", "none", 10),
                     ("sync", "deadline", 1), ("sync", "none", 1), ("sync", "overselect", 1)]
    assert len(trials) == 12 and {t.config.fl.stragglers.profiles["rural"].availability for t in trials} == {1.0, 0.7}


# --------------------------------------------------------------------------- the experiment
def _async_config(rounds: int = 4, rural: tuple[str, ...] = ("ips300/PC1",), **over):
    strag = {"profiles": {"urban": {"step_s": 1.0, "jitter": 0.2}, "rural": {"step_s": 3.0, "up_mbps": 5.0, "jitter": 0.3}},
             "assign": {c: "rural" for c in rural}, "default_profile": "urban"}
    fl = {"mode": "async", "rounds": rounds, "algorithm": "fedprox", "hparams": {"mu": 0.01},
          "async": {"buffer_size": 2, "concurrency": 3, "staleness": "polynomial"}, "stragglers": strag}
    return tiny_config(fl=fl, train={"max_local_steps": 2}, eval={"max_pairs": 1}, **over)


def test_an_async_run_resumes_from_a_checkpoint_exactly():
    from fedrsu.runs.in_process import in_process_experiment

    cfg = _async_config()
    whole = in_process_experiment(cfg)
    full = whole.run()
    half = in_process_experiment(cfg)
    half.step(), half.step()
    ckpt = half.checkpoint()
    half.close()
    again = in_process_experiment(cfg)
    again.restore(ckpt)
    rest = list(again.rounds())
    assert [m[S.ROUND] for m in rest] == [2, 3]
    for k, v in whole.state.params.items():
        assert np.array_equal(again.state.params[k], v), k
    assert rest[-1][S.TIME_SIM_CLOCK_S] == full[-1][S.TIME_SIM_CLOCK_S] and S.ASYNC_STALENESS_MEAN in rest[-1]
    assert S.STALENESS_TABLE in again.tables()
    whole.close(), again.close()


@pytest.mark.slow
@pytest.mark.parametrize("hosting", [{}, {"clients_per_actor": 2}], ids=["actor-per-client", "two-per-actor"])
def test_async_on_ray_equals_in_process(ray_local, hosting):
    from actors.launch import local_server
    from fedrsu.runs.in_process import in_process_experiment

    cfg = _async_config(runtime={"torch_threads": 1, **hosting})
    ref = in_process_experiment(cfg)
    ref_hist = ref.run()
    with local_server(cfg) as exp:
        hist = exp.run()
        for k, v in ref.state.params.items():
            assert np.array_equal(exp.state.params[k], v), k
    ref.close()
    assert [m[S.TIME_SIM_CLOCK_S] for m in hist] == [m[S.TIME_SIM_CLOCK_S] for m in ref_hist]
    assert [m[S.SEEN_EPE3D] for m in hist] == [m[S.SEEN_EPE3D] for m in ref_hist]


@pytest.mark.slow
def test_a_killed_actor_mid_buffer_loses_only_its_in_flight_update(ray_local):
    from actors.launch import local_server

    # every client equally fast: the crashed one restarts and trains again within the run
    cfg = _async_config(rounds=6, rural=(), runtime={"torch_threads": 1, "inject": {"crash": {"ips300/PC1": [0]}}})
    with local_server(cfg) as exp:
        records = []
        while not exp.done:
            exp.step()
            records.append(exp.last_record)
    drops = [(r.round, r.dropped["ips300/PC1"], r.causes["ips300/PC1"]) for r in records if "ips300/PC1" in r.dropped]
    assert len(drops) == 1 and drops[0][1].startswith("actor died") and drops[0][2] == S.CAUSE_FAULT
    assert exp.state.round == 6 and sum(len(r.arrived) for r in records) == 6 * 2  # every buffer filled
    assert any("ips300/PC1" in r.arrived for r in records)  # the restarted actor trained again


def test_the_report_draws_sync_and_async_runs_on_one_simulated_clock(tmp_path):
    from mlflow.tracking import MlflowClient

    from dashboards.figures import setting_labels, time_to_accuracy_figure
    from dashboards.runs import Sweep, TrialRecord

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(uri)
    exp = client.create_experiment("tta", artifact_location=str(tmp_path / "art"))
    runs = []
    for mode, k, seed, dt in (("sync", 1, 0, 10.0), ("sync", 1, 1, 10.0), ("async", 3, 0, 2.0), ("async", 10, 0, 5.0)):
        run = client.create_run(exp).info.run_id
        for step in range(4):
            client.log_metric(run, S.TIME_SIM_CLOCK_S, dt * (step + 1), step=step)
            client.log_metric(run, S.SEEN_EPE3D, 0.5 - 0.05 * step, step=step)
        params = {"fl.mode": mode, "fl.async.buffer_size": str(k), "seed": str(seed), "fl.algorithm": "fedavg"}
        runs.append(TrialRecord(run, f"t-{mode}-{k}-{seed}", "FINISHED", "tta", "p", {}, params, {}))
    labels = setting_labels(runs)
    assert labels[runs[0].run_id] == labels[runs[1].run_id] == "buffer_size=1; mode=sync"  # seeds fold together
    assert len(set(labels.values())) == 3
    path = time_to_accuracy_figure(uri, Sweep("tta", "tta", runs), tmp_path / "tta.png")
    assert path is not None and path.stat().st_size > 10_000
    nothing = client.create_run(exp).info.run_id
    client.log_metric(nothing, S.SEEN_EPE3D, 0.4, step=0)
    none = [TrialRecord(nothing, "n", "FINISHED", "tta", "p", {}, {}, {})]
    assert time_to_accuracy_figure(uri, Sweep("tta", "tta", none), tmp_path / "none.png") is None  # no clock: no figure
