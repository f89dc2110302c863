"""fl.privacy.dp: the accountant against published and closed-form values, clipping checked on what
the server receives, DP-FedAvg without noise equal to FedAvg, local DP, the budget, config errors."""
import math

import dp_accounting as dpa
import numpy as np
import pytest

from fedrsu.common import tracking_schema as S
from fedrsu.common.configtools import ConfigError
from fedrsu.fl.privacy import accountant
from fedrsu.fl.privacy.upload import VECTOR_KEY, buffer_mask
from fedrsu.fl.quadratic import vector

from conftest import tiny_config, write_grid
from privacy_support import FaultyClient, privacy, quadratic, run_private, uploads


# --------------------------------------------------------------------------- the accountant
def test_accountant_matches_abadi_et_al_moments_accountant_example():
    """Abadi et al., "Deep Learning with Differential Privacy", CCS 2016, Sec. 3.1: q = 0.01, sigma = 4,
    delta = 1e-5, T = 10000 steps give eps ~ 1.26 with the moments accountant. The RDP accountant is
    the same analysis with a tighter RDP -> (eps, delta) conversion, so it lands at or just below 1.26."""
    eps = accountant.epsilon_of(dpa.PoissonSampledDpEvent(0.01, dpa.GaussianDpEvent(4.0)), 10000, 1e-5)
    assert 0.95 <= eps <= 1.26


def _exact_gaussian_epsilon(mu: float, delta: float) -> float:
    """The exact epsilon of a Gaussian mechanism with sensitivity / std = mu at ``delta`` (Balle and Wang,
    "Improving the Gaussian Mechanism for Differential Privacy", ICML 2018, Theorem 8), by bisection."""
    phi = lambda x: 0.5 * (1 + math.erf(x / math.sqrt(2)))  # noqa: E731
    d = lambda e: phi(-e / mu + mu / 2) - math.exp(e) * phi(-e / mu - mu / 2)  # noqa: E731
    lo, hi = 0.0, 100.0
    for _ in range(200):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if d(mid) > delta else (lo, mid)
    return hi


@pytest.mark.parametrize("z,rounds", [(8.0, 10), (4.0, 50)])
def test_full_participation_is_the_gaussian_mechanism_on_twice_the_clip(z, rounds):
    """Every client every round (k = N): T Gaussian releases of a sum whose replace-one sensitivity is 2C
    with noise z*C, i.e. one Gaussian with sensitivity/std = 2 sqrt(T) / z. The RDP bound must lie above
    the exact epsilon (a missing factor 2 would put it below) and within 40 % of it."""
    eps = accountant.epsilon(z, 17, 17, rounds, 1e-5)
    exact = _exact_gaussian_epsilon(2 * math.sqrt(rounds) / z, 1e-5)
    assert exact <= eps <= 1.4 * exact, (exact, eps)


def test_fixed_size_sampling_uses_the_without_replacement_event_and_amplifies():
    ev = accountant.round_event(1.0, 200, 20)
    assert isinstance(ev, dpa.SampledWithoutReplacementDpEvent) and (ev.source_dataset_size, ev.sample_size) == (200, 20)
    sampled, full = accountant.epsilon(1.0, 200, 20, 100, 1e-5), accountant.epsilon(1.0, 200, 200, 100, 1e-5)
    assert 0 < sampled < full / 3
    # the library's own accountant on the same event agrees with the composed curve
    assert accountant.accountant_for(1.0, 200, 20, 100).get_epsilon(1e-5) == pytest.approx(sampled, rel=1e-6)
    assert accountant.epsilon(0.0, 200, 20, 1, 1e-5) == math.inf and accountant.epsilon(1.0, 200, 20, 0, 1e-5) == 0


def test_the_accountant_counts_the_clients_the_sampler_draws():
    """The event's sample size is what ``sample_clients`` draws (over-selection included), every round."""
    from fedrsu.fl.participation import clients_per_round, sample_clients
    from fedrsu.fl.privacy.server import PrivateAggregation

    ids = [f"pop/{i:05d}" for i in range(40)]
    for part, over in ((0.25, 1.0), (0.25, 1.3), (0.6, 1.8), (1.0, 1.0)):
        mech = PrivateAggregation(privacy({"dp": {"mode": "central", "noise_multiplier": 1.0}}), 40, part, 5, 0, over)
        assert {len(sample_clients(0, r, ids, part, over)) for r in range(20)} == {mech.sampled}
        assert mech.expected == clients_per_round(40, part)
        assert mech.epsilon(5) == accountant.epsilon(1.0, 40, mech.sampled, 5, 1e-5)


def test_calibrated_noise_meets_the_target_and_is_the_smallest_that_does():
    z = accountant.calibrate_noise(8.0, 1e-5, 17, 8, 20)
    assert accountant.epsilon(z, 17, 8, 20, 1e-5) <= 8.0 < accountant.epsilon(0.97 * z, 17, 8, 20, 1e-5)


# --------------------------------------------------------------------------- clipping and noise on the wire
def test_central_clipping_bounds_every_update_the_server_receives():
    fed = quadratic(n=4)
    run_private(fed, privacy({"dp": {"mode": "central", "clip_norm": 0.05, "noise_multiplier": 0.0}}), rounds=2)
    for rnd in range(2):
        got = uploads(fed.executor, rnd)
        assert set(got) == {"c0", "c1", "c2", "c3"}
        for c, up in got.items():
            assert set(up) == {VECTOR_KEY}  # an update vector, never the client's weights
            norm = np.linalg.norm(up[VECTOR_KEY][:-1].astype(np.float64))
            assert norm <= 0.05 * (1 + 1e-6)
            assert norm > 0.049  # these updates are longer than C: clipped to it, not merely small
            assert up[VECTOR_KEY][-1] == 1.0  # DP weighs every client equally


def test_buffers_can_have_their_own_clip_norm():
    """The quadratic model's float buffer (a mini-batch counter, +3 per round, like BatchNorm statistics
    it moves far more than the weights) is clipped on its own; the accountant then composes two Gaussians."""
    for buffer_clip, expect in ((10.0, 3.0), (1.0, 1.0)):
        fed = quadratic(n=3)
        cfg = privacy({"dp": {"mode": "central", "clip_norm": 0.05, "buffer_clip_norm": buffer_clip,
                              "noise_multiplier": 0.0}})
        run_private(fed, cfg)
        spec = next(p.spec for stage, payloads, _ in fed.executor.stages if stage == "begin" for p in payloads.values())
        assert spec.buffer_keys == {"body.seen"}
        mask = buffer_mask(spec, fed.state.params)
        for up in uploads(fed.executor).values():
            delta = up[VECTOR_KEY][:-1].astype(np.float64)
            assert np.linalg.norm(delta[~mask]) == pytest.approx(0.05, rel=1e-5)
            assert delta[mask] == pytest.approx([expect])
    assert accountant.epsilon(2.0, 3, 3, 5, 1e-5, groups=2) > accountant.epsilon(2.0, 3, 3, 5, 1e-5)


def _forget(client, stage, reply):
    """Lose the privacy session after the announcement: the client then uploads its plain weights."""
    client._session = None
    return reply


def test_an_upload_that_skipped_the_privacy_transform_is_never_aggregated():
    fed = quadratic(n=3)
    fed.executor._clients["c1"] = FaultyClient(fed.executor._clients["c1"], _forget)
    (rec,) = run_private(fed, privacy({"dp": {"mode": "central", "clip_norm": 0.05, "noise_multiplier": 0.0}}))
    assert rec.arrived == ["c0", "c2"] and rec.dropped["c1"].startswith("privacy: the upload is not round 0's private")
    assert set(uploads(fed.executor)["c1"]) == {"body.w", "body.seen", "head.w"}  # what it sent: weights


def test_dp_without_noise_and_with_a_huge_clip_is_fedavg():
    plain, dp = quadratic(n=4), quadratic(n=4)
    recs = run_private(plain, None, rounds=5)
    drecs = run_private(dp, privacy({"dp": {"mode": "central", "clip_norm": 1e6, "noise_multiplier": 0.0}}), rounds=5)
    np.testing.assert_allclose(vector(dp.state.params), vector(plain.state.params), rtol=1e-6, atol=1e-6)
    assert not np.allclose(vector(plain.state.params), 0)  # it moved
    assert [r.arrived for r in drecs] == [r.arrived for r in recs]
    assert drecs[-1].protocol["privacy/epsilon"] == math.inf and drecs[-1].protocol["privacy/noise_std"] == 0


def test_dp_without_noise_is_fedavg_on_the_lidar_model():
    """Through the Experiment with RSU clients (equal sample counts here, so DP's equal weights are FedAvg's).
    One round: Adam's steps on near-zero gradients turn float rounding into lr-sized differences later on
    (the quadratic test above checks several rounds)."""
    from fedrsu.runs.in_process import in_process_experiment

    def final(**fl):
        exp = in_process_experiment(tiny_config(fl={"rounds": 1, **fl}))
        hist = exp.run()
        exp.close()
        return exp.state.params, hist

    base, _ = final()
    priv, hist = final(privacy={"dp": {"mode": "central", "clip_norm": 1e6, "noise_multiplier": 0.0}})
    for k, v in base.items():
        if np.issubdtype(v.dtype, np.floating):  # a counter (num_batches_tracked) keeps its value under DP
            np.testing.assert_allclose(priv[k], v, rtol=1e-5, atol=1e-6, err_msg=k)
    assert hist[-1]["privacy/clip_norm"] == 1e6 and "comm/privacy_bytes_down" in hist[-1]


def test_central_noise_has_the_configured_scale():
    fed = quadratic(n=4, dim=4000, steps=1)
    start = vector(fed.state.params)
    mech_cfg = privacy({"dp": {"mode": "central", "clip_norm": 1e-6, "noise_multiplier": 2.0, "seeded_noise": True}})
    (rec,) = run_private(fed, mech_cfg)
    step = vector(fed.state.params) - start  # (sum of 4 updates of norm 1e-6 + N(0, (2 * 1e-6)^2)) / 4
    assert rec.protocol["privacy/noise_std"] == pytest.approx(2e-6)
    assert np.std(step) == pytest.approx(2e-6 / 4, rel=0.05)


def test_local_dp_noises_each_update_before_it_leaves():
    fed = quadratic(n=3, dim=2000)
    cfg = privacy({"dp": {"mode": "local", "clip_norm": 0.01, "noise_multiplier": 1.0}})
    (rec,) = run_private(fed, cfg, total_rounds=4)
    for up in uploads(fed.executor).values():
        delta = up[VECTOR_KEY][:-1].astype(np.float64)
        assert np.linalg.norm(delta) > 10 * 0.01  # clipped to 0.01, then noise of std 0.01 on 2000 coordinates
        assert np.std(delta) == pytest.approx(0.01, rel=0.1)
    assert rec.protocol["privacy/epsilon"] == pytest.approx(accountant.epsilon(1.0, 3, 3, 1, 1e-5, local=True))


def test_adaptive_clipping_moves_the_clip_norm_towards_the_quantile():
    fed = quadratic(n=4)
    cfg = privacy({"dp": {"mode": "central", "clip_norm": 1e-3, "noise_multiplier": 0.5, "adaptive_clip": True,
                          "target_quantile": 0.5, "clip_lr": 0.5, "seeded_noise": True}})
    recs = run_private(fed, cfg, rounds=4)
    clips = [r.protocol["privacy/clip_norm"] for r in recs]
    assert clips[0] == 1e-3 and all(b > a for a, b in zip(clips, clips[1:]))  # every update was clipped: C grows
    assert recs[0].protocol["privacy/unclipped_share"] == pytest.approx(0.0, abs=0.2)
    for up in uploads(fed.executor, 0).values():
        assert up[VECTOR_KEY][-1] == 0.0 and up[VECTOR_KEY][-2] == 1.0  # the indicator b, after the weight
    assert fed.state.hook_state["privacy"]["clip_norm"] > clips[-1]  # checkpointed with the server's hook state


# --------------------------------------------------------------------------- the budget
def _experiment(**dp):
    from fedrsu.runs.in_process import in_process_experiment

    return in_process_experiment(tiny_config(fl={"rounds": 6, "privacy": {"dp": {"mode": "central", **dp}}},
                                             eval={"max_pairs": 1}, train={"max_local_steps": 1}))


def test_run_stops_when_the_budget_would_be_spent():
    # 3 clients, all every round, z = 4: eps(2 rounds) < 3.4 < eps(3 rounds)
    assert accountant.epsilon(4.0, 3, 3, 2, 1e-5) < 3.4 < accountant.epsilon(4.0, 3, 3, 3, 1e-5)
    exp = _experiment(noise_multiplier=4.0, target_epsilon=3.4, on_target="stop", clip_norm=0.1)
    hist = exp.run()
    exp.close()
    assert len(hist) == 2 and exp.done and exp.state.round == 2
    assert all(h["privacy/epsilon"] <= 3.4 for h in hist) and "seen/epe3d" in hist[-1]  # the last round is evaluated


def test_target_epsilon_derives_the_noise_multiplier():
    exp = _experiment(target_epsilon=5.0)
    assert exp.protocol.noise_multiplier == pytest.approx(accountant.calibrate_noise(5.0, 1e-5, 3, 3, 6))
    assert exp.protocol.epsilon(6) <= 5.0
    exp.close()


def test_adaptive_clip_norm_and_epsilon_continue_after_a_restore():
    dp = {"noise_multiplier": 1.0, "clip_norm": 0.01, "adaptive_clip": True, "seeded_noise": True}
    exp = _experiment(**dp)
    first = [exp.step() for _ in range(2)]
    ckpt = exp.checkpoint()
    clip = ckpt["hook_state"]["privacy"]["clip_norm"]
    assert clip != first[-1]["privacy/clip_norm"]  # moved after round 1, to be used in round 2
    exp.close()
    again = _experiment(**dp)
    again.restore(ckpt)
    m = again.step()
    again.close()
    assert m["round"] == 2 and m["privacy/clip_norm"] == clip
    assert m["privacy/epsilon"] == pytest.approx(again.protocol.epsilon(3)) and m["privacy/epsilon"] > first[-1]["privacy/epsilon"]


# --------------------------------------------------------------------------- configuration
@pytest.mark.parametrize("algorithm", ["scaffold", "local", "central", "fednova", "feddyn", "pfedgraph"])
def test_algorithms_that_do_not_average_uploads_are_refused(algorithm):
    from fedrsu.fl.experiment import round_protocol
    from fedrsu.fl.algorithms import build_algorithm

    cfg = tiny_config(fl={"algorithm": algorithm, "privacy": {"dp": {"mode": "central", "noise_multiplier": 1.0}}})
    with pytest.raises(ConfigError, match=f"fl.algorithm '{algorithm}'") as err:
        round_protocol(cfg, build_algorithm(algorithm), 3)
    assert err.value.key == "fl.privacy.dp.mode"


@pytest.mark.parametrize("dp,key", [
    ({"mode": "central"}, "fl.privacy.dp.noise_multiplier"),
    ({"mode": "central", "noise_multiplier": -1.0}, "fl.privacy.dp.noise_multiplier"),
    ({"mode": "central", "noise_multiplier": 1.0, "target_epsilon": 2.0}, "fl.privacy.dp.noise_multiplier"),
    ({"mode": "central", "target_epsilon": 2.0, "on_target": "stop"}, "fl.privacy.dp.noise_multiplier"),
    ({"mode": "local", "noise_multiplier": 1.0, "adaptive_clip": True}, "fl.privacy.dp.adaptive_clip"),
    ({"mode": "central", "noise_multiplier": 1.0, "clip_norm": 0}, "fl.privacy.dp.clip_norm"),
    ({"mode": "central", "noise_multiplier": 1.0, "delta": 1.0}, "fl.privacy.dp.delta"),
    ({"mode": "centre"}, "fl.privacy.dp.mode"),
    ({"noise": 1.0}, "fl.privacy.dp.noise"),
])
def test_bad_privacy_config_names_the_key(dp, key):
    with pytest.raises(ConfigError) as err:
        tiny_config(fl={"privacy": {"dp": dp}})
    assert err.value.key == key, err.value


def test_privacy_keys_are_grid_axes(tmp_path):
    from fedrsu.runs.grid import load_grid

    grid = load_grid(write_grid(tmp_path / "g.yaml", {"fl.privacy.dp.noise_multiplier": [0.5, 1.0],
                                                      "fl.privacy.secagg.enabled": [False, True]},
                                fl={"privacy": {"dp": {"mode": "central"}}}))
    cfgs = [t.config for t in grid.trials()]
    assert [(c.fl.privacy.dp.noise_multiplier, c.fl.privacy.secagg.enabled) for c in cfgs] == [
        (0.5, False), (0.5, True), (1.0, False), (1.0, True)]
    with pytest.raises(ConfigError, match="fl.algorithm 'scaffold'"):
        load_grid(write_grid(tmp_path / "bad.yaml", {"fl.algorithm": ["fedavg", "scaffold"]},
                             fl={"privacy": {"secagg": {"enabled": True}}}))


@pytest.mark.slow
def test_a_tune_sweep_stops_at_the_budget_where_the_in_process_run_does(ray_local, tmp_path):
    """The one run loop: the Tune trial asks the server whether the run is done, as the in-process run does."""
    from mlflow.tracking import MlflowClient

    from actors.sweep_driver import run_sweep
    from conftest import write_grid
    from dashboards.tables import child_runs
    from fedrsu.runs.in_process import in_process_experiment

    dp = {"mode": "central", "noise_multiplier": 4.0, "target_epsilon": 3.4, "on_target": "stop", "clip_norm": 0.1}
    sections = {"fl": {"rounds": 6, "privacy": {"dp": dp}}, "eval": {"max_pairs": 1}, "train": {"max_local_steps": 1}}
    grid = write_grid(tmp_path / "dp.yaml", {"fl.algorithm": ["fedavg"]}, runtime={"clients_per_actor": "auto"}, **sections)
    result = run_sweep(grid, project_dir=tmp_path)
    assert result.errors == [] and result.finished == 1
    exp = in_process_experiment(tiny_config(**sections))
    hist = exp.run()
    exp.close()
    (child,) = child_runs(result.tracking_uri, result.parent_run_id)
    logged = MlflowClient(result.tracking_uri).get_metric_history(child.info.run_id, S.mlflow_metric_name(S.PRIVACY_EPSILON))
    assert [m.step for m in logged] == [h["round"] for h in hist] == [0, 1]  # 6 rounds asked, stopped before the 3rd
    assert [m.value for m in logged] == pytest.approx([h["privacy/epsilon"] for h in hist]) and logged[-1].value <= 3.4
    assert child.data.metrics["summary/rounds"] == 2.0 and child.info.status == "FINISHED"
