"""fl.privacy.secagg: the secure sum equals the plain sum within the quantisation step, with and without
dropouts (a real killed Ray actor among them); the server never sees one client's unmasked update; a
wrong or missing share fails the round with a clear error, never a wrong sum."""
import dataclasses

import numpy as np
import pytest

from fedrsu.fl.privacy.quantize import dequantize, quantize, ring_scale
from fedrsu.fl.privacy.secagg import SecAggClient, SecAggError, SecAggServer
from fedrsu.fl.privacy.upload import MASKED_KEY, update_vector
from fedrsu.fl.quadratic import vector
from fedrsu.fl.wire import FailureCause
from fedrsu.config.stragglers import LatencyProfile, StragglerConfig

from conftest import tiny_config
from privacy_support import FaultyClient, drop_after_fit, privacy, quadratic, run_private, uploads

BITS = 32
SECAGG = {"secagg": {"enabled": True, "clip_value": 50.0, "buffer_clip_value": 50.0}}


# --------------------------------------------------------------------------- the protocol, both roles
class Round:
    """One protocol round of ``n`` clients on random inputs, driven stage by stage."""

    def __init__(self, n=6, d=1000, threshold=0.6, seed=0, degree=16):
        rng = np.random.default_rng(seed)
        self.ids = [f"c{i:02d}" for i in range(n)]
        self.x = {c: rng.normal(0.0, 1.0, d) for c in self.ids}
        self.scale = float(ring_scale(BITS, n * 10.0, n))
        self.clients = {c: SecAggClient(c, 7, BITS) for c in self.ids}
        self.server = SecAggServer(7, BITS, threshold, degree)
        setup = self.server.setup({c: self.clients[c].advertise() for c in self.ids})
        inbox = self.server.route({c: self.clients[c].share(setup) for c in self.ids})
        for c in self.ids:
            self.clients[c].receive(inbox[c], self.server.u2)

    def masked(self, drop=()):
        return {c: self.clients[c].mask(quantize(self.x[c], self.scale, BITS)) for c in self.ids if c not in drop}

    def replies(self, masked, silent=()):
        survivors, dropped = self.server.split(list(masked))
        return {c: self.clients[c].unmask(survivors, dropped) for c in survivors if c not in silent}

    def plain(self, members):
        return sum(self.x[c] for c in members)


@pytest.mark.parametrize("drop,silent", [((), ()), (("c02",), ()), (("c00", "c05"), ()), (("c01",), ("c03",))])
def test_secure_sum_is_the_plain_sum_within_the_quantisation_step(drop, silent):
    """No dropout; one or two clients dropping after sharing their keys (their pairwise masks are rebuilt
    from the survivors' shares); a survivor whose masked input arrived but who answers no unmask request."""
    rnd = Round()
    masked = rnd.masked(drop)
    total = dequantize(rnd.server.unmask(masked, rnd.replies(masked, silent)), rnd.scale, BITS)
    err = np.abs(total - rnd.plain(masked))
    assert err.max() <= len(masked) / (2 * rnd.scale)  # each input rounds by at most half a step
    assert err.max() < 1e-6


def test_sparse_neighbourhoods_of_large_rounds_still_sum_exactly():
    """SecAgg+'s graph: 40 clients, 6 neighbours each (t = 5 of 7), 4 dropouts after sharing."""
    rnd = Round(n=40, d=300, degree=6)
    nb = rnd.server.setup_msg.neighbours
    assert {len(v) for v in nb.values()} == {6} and all(c in nb[v] for c in nb for v in nb[c])
    assert rnd.server.threshold == 5 and all(len(cl._pair_keys) == 6 for cl in rnd.clients.values())
    drop: list[str] = []  # 4 dropouts, at most 2 in any neighbourhood of 7 (a survivor refuses below t = 5)
    for c in rnd.ids:
        if len(drop) < 4 and all(len({c, *drop} & {v, *nb[v]}) <= 2 for v in rnd.ids):
            drop.append(c)
    masked = rnd.masked(drop=drop)
    total = dequantize(rnd.server.unmask(masked, rnd.replies(masked)), rnd.scale, BITS)
    assert np.abs(total - rnd.plain(masked)).max() <= len(masked) / (2 * rnd.scale)


def test_masked_inputs_reveal_nothing_on_their_own():
    rnd = Round(n=4)
    masked = rnd.masked()
    for c, y in masked.items():
        seen = dequantize(y, rnd.scale, BITS)
        for v in rnd.ids:
            assert abs(np.corrcoef(seen, rnd.x[v])[0, 1]) < 0.15  # uniform noise, not a client's input
        half = 2**31 / rnd.scale  # the ring's range in real units: uniform over [-half, half)
        assert np.std(seen) == pytest.approx(half / np.sqrt(3), rel=0.1) and half > 10 * np.std(rnd.x[c])


def test_a_wrong_self_mask_share_fails_the_round_not_the_sum():
    rnd = Round()
    masked = rnd.masked()
    replies = rnd.replies(masked)
    holder = "c00"
    idx, share = replies[holder].b["c03"]
    bad = {**replies[holder].b, "c03": (idx, bytes([share[0] ^ 1]) + share[1:])}
    replies[holder] = dataclasses.replace(replies[holder], b=bad)
    with pytest.raises(SecAggError, match="client 'c03''s rebuilt self-mask seed does not match its commitment"):
        rnd.server.unmask(masked, replies)


def test_a_wrong_mask_key_share_of_a_dropped_client_fails_the_round():
    rnd = Round()
    masked = rnd.masked(drop=("c04",))
    replies = rnd.replies(masked)
    idx, s0, s1 = replies["c00"].s_sk["c04"]
    replies["c00"] = dataclasses.replace(replies["c00"], s_sk={"c04": (idx, s0, bytes(16))})
    with pytest.raises(SecAggError, match="client 'c04''s rebuilt mask key"):
        rnd.server.unmask(masked, replies)


def test_missing_shares_or_survivors_fail_the_round():
    rnd = Round(n=5)  # t = 3
    masked = rnd.masked()
    replies = rnd.replies(masked)
    with pytest.raises(SecAggError, match="2 share\\(s\\) of client .* the threshold is 3"):
        rnd.server.unmask(masked, {c: replies[c] for c in ["c00", "c01"]})
    with pytest.raises(SecAggError, match="fewer than the threshold 3"):
        rnd.server.split(["c00", "c01"])


def test_clients_refuse_requests_that_would_unmask_one_input():
    rnd = Round(n=4)
    rnd.masked()
    with pytest.raises(SecAggError, match="must split U2"):  # both secrets of c01: its input in the clear
        rnd.clients["c00"].unmask(["c00", "c01", "c02", "c03"], ["c01"])
    with pytest.raises(SecAggError, match="threshold"):
        rnd.clients["c00"].unmask(["c00"], ["c01", "c02", "c03"])


def test_a_tampered_share_ciphertext_does_not_decrypt():
    rnd = Round(n=4)
    victim = rnd.clients["c01"]
    ct = victim._inbox["c02"]
    victim._inbox["c02"] = ct[:-1] + bytes([ct[-1] ^ 1])
    masked = rnd.masked()
    survivors, dropped = rnd.server.split(list(masked))
    with pytest.raises(SecAggError, match="the share from 'c02' does not decrypt"):
        victim.unmask(survivors, dropped)


# --------------------------------------------------------------------------- through the round loop
def test_secagg_round_is_fedavg_and_the_server_sees_only_masked_updates():
    samples = [1, 3, 2, 5, 4]  # FedAvg's sample weights survive secure aggregation
    plain, sec = quadratic(n=5, samples=samples), quadratic(n=5, samples=samples)
    run_private(plain, None, rounds=3)
    recs = run_private(sec, privacy(SECAGG), rounds=3)
    step = 50.0 * sum(samples) / (2**31 - 1 - 5)  # the finest scale of a coordinate of a round's sum
    np.testing.assert_allclose(vector(sec.state.params), vector(plain.state.params), atol=10 * step)
    assert recs[-1].protocol["comm/privacy_bytes_up"] > 0 and recs[-1].protocol["time/privacy_s"] > 0
    # what the server received: for each client a uniform-looking ring vector, never its update
    ex = sec.executor
    received = uploads(ex)
    start = {k: np.asarray(v) for k, v in ex._clients["c0"].last_global.items()}
    spec = next(p.spec for stage, payloads, _ in ex.stages if stage == "begin" for p in payloads.values())
    for c, up in received.items():
        assert set(up) == {MASKED_KEY} and up[MASKED_KEY].dtype == np.uint32
        seen = up[MASKED_KEY].astype(np.float64)
        for v in received:
            true = update_vector(spec, start, ex.trained[v]) * samples[int(v[1:])]
            assert np.abs(true).max() > 1e-3  # the client did move
            assert not np.allclose(seen[: true.size], true, atol=1.0)  # as integers: far from it
            assert not np.allclose(seen[: true.size] * step, true, atol=1.0)  # as fixed point: far from it too
    replies = [r for _, _, out in ex.stages for r in out.values()]
    assert all(not isinstance(r, np.ndarray) for r in replies)  # protocol replies: keys, ciphertexts, shares


def test_partial_participation_and_simulated_stragglers_never_enter_the_protocol():
    fed = quadratic(n=6, prefix="pop/0000")  # population ids: the straggler config checks client ids
    slow = ["pop/00001", "pop/00004"]
    strag = StragglerConfig(policy="deadline", deadline_s=5.0, profiles={"slow": LatencyProfile(step_s=10.0)},
                            assign={c: "slow" for c in slow})
    recs = run_private(fed, privacy(SECAGG), rounds=4, participation=0.67, stragglers=strag)
    begins = [payloads for stage, payloads, _ in fed.executor.stages if stage == "begin"]
    assert len(begins) == 4 and any(set(slow) & set(r.sampled) for r in recs)
    for rec, payloads in zip(recs, begins):
        assert len(rec.sampled) == 4 and set(payloads) == set(rec.arrived) and not set(slow) & set(payloads)
        assert set(rec.dropped) == set(rec.sampled) - set(rec.arrived)


def _wrong_shares(client, stage, reply):
    """Answer the unmask stage with zeroed self-mask shares (a faulty client's reply)."""
    if stage != "unmask":
        return reply
    return dataclasses.replace(reply, b={v: (i, bytes(16)) for v, (i, _) in reply.b.items()})


def test_a_wrong_share_fails_the_round_with_a_clear_error_and_changes_nothing():
    fed = quadratic(n=3)
    fed.executor._clients["c0"] = FaultyClient(fed.executor._clients["c0"], _wrong_shares)
    before = {k: v.copy() for k, v in fed.state.params.items()}
    with pytest.raises(SecAggError, match="does not match its commitment: a share is wrong"):
        run_private(fed, privacy(SECAGG))
    assert fed.state.round == 0 and all(np.array_equal(before[k], v) for k, v in fed.state.params.items())


def test_clients_missing_the_deadline_after_sharing_keys_leave_the_survivors_fedavg():
    samples = [2, 1, 4, 3, 1]
    plain, sec = quadratic(n=5, samples=samples), quadratic(n=5, samples=samples)
    for fed in (plain, sec):
        drop_after_fit(fed, {"c1", "c3"})
    run_private(plain, None, rounds=2)
    recs = run_private(sec, privacy(SECAGG), rounds=2)
    assert recs[-1].arrived == ["c0", "c2", "c4"] and recs[-1].dropped["c3"].startswith("late")
    step = 50.0 * sum(samples) / (2**31 - 1 - 5)
    np.testing.assert_allclose(vector(sec.state.params), vector(plain.state.params), atol=10 * step)
    assert not np.allclose(vector(sec.state.params), 0)


def test_too_few_survivors_fail_the_round():
    fed = quadratic(n=3)  # t = 2: one survivor's sum would be its update
    drop_after_fit(fed, {"c1", "c2"}, "actor died: test", FailureCause.FAULT)
    with pytest.raises(SecAggError, match="1 masked input\\(s\\) arrived, fewer than the threshold 2"):
        run_private(fed, privacy(SECAGG))


def test_secagg_with_central_dp_adds_the_noise_to_the_unmasked_sum():
    fed = quadratic(n=4, dim=3000, steps=1)
    start = vector(fed.state.params)
    cfg = privacy({**SECAGG, "dp": {"mode": "central", "clip_norm": 1e-6, "noise_multiplier": 3.0, "seeded_noise": True}})
    (rec,) = run_private(fed, cfg)
    assert np.std(vector(fed.state.params) - start) == pytest.approx(3e-6 / 4, rel=0.05)
    assert rec.protocol["privacy/epsilon"] > 0 and set(uploads(fed.executor)["c0"]) == {MASKED_KEY}


def test_secagg_on_the_lidar_model_is_fedavg_within_the_quantisation_step():
    from fedrsu.runs.in_process import in_process_experiment

    def one_round(**fl):
        exp = in_process_experiment(tiny_config(fl={"rounds": 1, **fl}, eval={"max_pairs": 1}))
        hist = exp.run()
        exp.close()
        return exp.state.params, hist[-1]

    base, _ = one_round()
    sec, metrics = one_round(privacy={"secagg": {"enabled": True}})
    for k, v in base.items():  # 3 clients, bits 32: steps of 3 * 10 / 2^31 (weights), 3 * 1e4 / 2^31 (buffers)
        np.testing.assert_allclose(sec[k], v, atol=2e-5, rtol=1e-6, err_msg=k)
    assert metrics["comm/privacy_bytes_up"] > 0 and metrics["comm/bytes_up"] > 0


# --------------------------------------------------------------------------- a real dead actor
@pytest.mark.slow
def test_secagg_survives_a_killed_client_actor_mid_round(ray_local):
    """The crashed client has shared its keys (the stages before training) and dies while training: the
    survivors' shares rebuild its mask key, and the round's sum is the survivors' plain FedAvg."""
    from actors.launch import local_server

    a, b, c = "dair_v2x/yizhuang02", "dair_v2x/yizhuang06", "ips300/PC1"

    def first_round(**fl):
        cfg = tiny_config(data={"clients": [a, b, c], "unseen_clients": [], "num_points": 64},
                          train={"max_local_steps": 2, "batch_size": 2}, eval={"max_pairs": 1, "batch_size": 1},
                          fl={"rounds": 2, **fl}, runtime={"inject": {"crash": {c: [0]}}})
        with local_server(cfg) as exp:
            exp.step()
            rec, params = exp.last_record, exp.state.params
            exp.step()
            return rec, params, exp.last_record

    plain, plain_params, _ = first_round()
    rec, params, after = first_round(privacy={"secagg": {"enabled": True}})
    assert rec.arrived == plain.arrived == [a, b] and rec.dropped[c].startswith("actor died")
    assert rec.protocol["comm/privacy_bytes_up"] > 0
    for k, v in plain_params.items():
        np.testing.assert_allclose(params[k], v, atol=2e-5, rtol=1e-6, err_msg=k)
    assert after.arrived == [a, b, c]  # restored, it takes part in the next round's protocol


@pytest.mark.slow
def test_secagg_with_clients_parked_between_its_stages_on_a_hosting_actor(ray_local):
    """Three clients on one actor that keeps one built at a time: each protocol stage and fit rebuilds a
    client from its parked state, and its round session (keys, seeds) travels with it. Same weights as
    secure aggregation in process."""
    from actors.launch import local_server
    from fedrsu.runs.in_process import in_process_experiment

    cfg = tiny_config(data={"clients": ["dair_v2x/yizhuang02", "dair_v2x/yizhuang06", "ips300/PC1"],
                            "unseen_clients": [], "num_points": 64},
                      train={"max_local_steps": 1, "batch_size": 2}, eval={"max_pairs": 1, "batch_size": 1},
                      fl={"rounds": 2, "privacy": {"secagg": {"enabled": True}}},
                      runtime={"clients_per_actor": 3, "live_clients_per_actor": 1})
    local = in_process_experiment(cfg)
    local.run()
    with local_server(cfg) as exp:
        assert len(exp.executor.hosts) == 1 and not exp.executor.preload
        hist = exp.run()
        assert [m["participation/arrived"] for m in hist] == [3, 3]
        for k, v in local.state.params.items():
            np.testing.assert_allclose(exp.state.params[k], v, atol=2e-5, rtol=1e-6, err_msg=k)
