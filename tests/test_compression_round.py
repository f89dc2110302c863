"""fl.compression in the FL round (in process): the logged bytes are the encoded ones, every weight-averaging
algorithm runs on decoded updates, error feedback's residual is client state that a checkpoint carries, the
simulated clock charges the encoded size, and the config refuses what it cannot do. The codecs themselves are
tested in tests/test_compression_codecs.py; here bf16 / fp16 stand for any lossy chain."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fedrsu.common import params as P
from fedrsu.common import tracking_schema as S
from fedrsu.common.configtools import ConfigError
from fedrsu.fl.compression import Encoded, parse_chain
from fedrsu.fl.compression.params import RESIDUAL_KEY, CompressedParams, decode_params, encode_params
from fedrsu.fl.experiment import Experiment
from fedrsu.runs.in_process import in_process_experiment
from fedrsu.sceneflow.model import initial_params

from conftest import tiny_config, write_grid

CLIENTS = ["dair_v2x/yizhuang02", "ips300/PC1"]
ROOT = Path(__file__).resolve().parents[1]


def small(upload: str = "none", rounds: int = 2, algorithm: str = "fedavg", runtime: dict | None = None, **fl):
    compression = {"upload": upload, **fl.pop("compression", {})}
    return tiny_config(data={"clients": CLIENTS, "unseen_clients": [], "num_points": 64},
                       train={"max_local_steps": 1, "batch_size": 2}, eval={"max_pairs": 1, "batch_size": 1},
                       fl={"algorithm": algorithm, "rounds": rounds, "compression": compression, **fl},
                       runtime=runtime or {})


class RecordingExecutor:
    """The real in-process executor, keeping every fit result as it came back from the clients (encoded)."""

    def __init__(self, inner):
        self.inner, self.results = inner, []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def fit(self, *args):
        got = self.inner.fit(*args)
        self.results.append(got)
        return got


def recorded(exp: Experiment) -> RecordingExecutor:
    exp.wire._inner = RecordingExecutor(exp.wire._inner)
    return exp.wire._inner


def run(cfg, rounds: int | None = None) -> tuple[list[dict], P.Params, Experiment]:
    exp = in_process_experiment(cfg)
    try:
        history = [exp.step() for _ in range(rounds or cfg.fl.rounds)]
    finally:
        exp.close()
    return history, exp.state.params, exp


def encoded_nbytes(value) -> int:
    return sum(v.nbytes for v in value.entries.values())


# --------------------------------------------------------------------------- bytes
def test_bf16_upload_logs_the_encoded_bytes_about_half_of_float32():
    exp = in_process_experiment(small("bf16"))
    try:
        spy = recorded(exp)
        m = exp.step()
    finally:
        exp.close()
    (results,) = spy.results
    sent = {c: u.params for c, u in results.items()}
    assert all(isinstance(p, CompressedParams) and any(isinstance(v, Encoded) for v in p.values()) for p in sent.values())
    assert m[S.COMM_BYTES_UP] == sum(encoded_nbytes(p) for p in sent.values())
    for c, p in sent.items():
        assert m[S.comm_client_bytes(c, "up")] == encoded_nbytes(p)
    float32 = len(CLIENTS) * P.nbytes(initial_params(small()))
    assert 0.49 * float32 < m[S.COMM_BYTES_UP] < 0.51 * float32
    assert m[S.COMM_COMPRESSION_RATIO] == pytest.approx(float32 / m[S.COMM_BYTES_UP])
    chain = parse_chain("bf16", "t")
    for p in sent.values():  # bf16 loses at most 2^-8 of each coordinate of the delta
        delta = np.sqrt(sum(float(np.sum(chain.decode(v).astype(np.float64) ** 2)) for v in p.values()
                            if isinstance(v, Encoded)))
        assert 0 < p.error_norm <= 2**-8 * delta
    assert m[S.COMM_ERROR_NORM] == pytest.approx(np.mean([p.error_norm for p in sent.values()]))


def test_no_compression_logs_float32_and_no_compression_metrics():
    (m,), _, exp = run(small("none"), 1)
    assert exp.wire is None and m[S.COMM_BYTES_UP] == len(CLIENTS) * P.nbytes(initial_params(small()))
    assert S.COMM_COMPRESSION_RATIO not in m and S.COMM_ERROR_NORM not in m


def test_download_compression_sends_the_encoded_broadcast_and_clients_train_from_it():
    (m,), params, _ = run(small("none", compression={"download": "bf16"}), 1)
    float32 = P.nbytes(initial_params(small()))
    assert 0.49 * len(CLIENTS) * float32 < m[S.COMM_BYTES_DOWN] < 0.51 * len(CLIENTS) * float32
    assert m[S.COMM_BYTES_UP] == len(CLIENTS) * float32  # the upload is float32 as configured
    (plain,), reference, _ = run(small("none"), 1)
    assert plain[S.COMM_BYTES_DOWN] == len(CLIENTS) * float32
    assert m[S.TRAIN_LOSS] == pytest.approx(plain[S.TRAIN_LOSS], rel=0.05)  # trained from the bf16-rounded model
    assert any(not np.array_equal(params[k], reference[k]) for k in params)
    bf16 = parse_chain("bf16", "t")  # the server's model stays float32: its change lands on its own weights
    w = params["head.1.weight"]
    assert not np.array_equal(bf16.decode(bf16.encode(w, np.random.default_rng(0))), w)


# --------------------------------------------------------------------------- algorithms
AVERAGING = ["fedavg", "fedavgm", "fedprox", "fedadam", "fednova", "feddyn", "scaffold", "fedper", "ditto", "pfedgraph"]


@pytest.mark.slow
@pytest.mark.parametrize("algorithm", AVERAGING)
def test_weight_averaging_algorithms_aggregate_decoded_updates(algorithm):
    """One round with bf16 uploads: half the bytes (SCAFFOLD's control-variate change included, FedPer's shared
    keys only) and the float32 run's weights up to bf16's error of the update."""
    (m,), params, _ = run(small("bf16", algorithm=algorithm), 1)
    (ref,), reference, _ = run(small("none", algorithm=algorithm), 1)
    assert 1.99 < ref[S.COMM_BYTES_UP] / m[S.COMM_BYTES_UP] < 2.01
    assert m[S.COMM_COMPRESSION_RATIO] == pytest.approx(ref[S.COMM_BYTES_UP] / m[S.COMM_BYTES_UP], rel=1e-3)
    assert np.isfinite(m[S.TRAIN_LOSS])
    start = initial_params(small())
    for k in reference:
        if P.is_float(reference[k]):
            step = float(np.max(np.abs(reference[k] - start[k])))
            np.testing.assert_allclose(params[k], reference[k], atol=0.05 * step + 1e-6, err_msg=k)


def test_scaffold_uploads_its_control_variate_change_compressed():
    exp = in_process_experiment(small("bf16", algorithm="scaffold"))
    try:
        spy = recorded(exp)
        exp.step()
    finally:
        exp.close()
    for u in spy.results[0].values():
        (extra,) = u.extras.values()
        assert isinstance(extra, CompressedParams) and extra.relative == frozenset()


@pytest.mark.parametrize("algorithm", ["central", "local"])
def test_central_and_local_send_nothing_to_compress(algorithm):
    (m,), _, exp = run(small("bf16", algorithm=algorithm), 1)
    assert exp.wire is None and S.COMM_COMPRESSION_RATIO not in m
    if algorithm == "local":
        assert m[S.COMM_BYTES_UP] == 0


def test_local_dp_compresses_the_clipped_noised_update():
    dp = {"mode": "local", "noise_multiplier": 0.01, "clip_norm": 1.0, "seeded_noise": True}
    (m,), params, _ = run(small("bf16", privacy={"dp": dp}), 1)
    (ref,), reference, _ = run(small("none", privacy={"dp": dp}), 1)
    assert 1.99 < ref[S.COMM_BYTES_UP] / m[S.COMM_BYTES_UP] < 2.01
    assert m[S.PRIVACY_EPSILON] == ref[S.PRIVACY_EPSILON]
    for k in reference:
        if P.is_float(reference[k]):
            step = float(np.max(np.abs(reference[k] - initial_params(small())[k])))
            np.testing.assert_allclose(params[k], reference[k], atol=0.02 * step + 1e-6, err_msg=k)


# --------------------------------------------------------------------------- error feedback
def test_error_feedback_sends_over_rounds_the_sum_of_the_deltas_less_the_last_residual():
    """EF's invariant: sum_t decode(encode(delta_t + e_t)) = sum_t delta_t - e_T, whatever the codec loses."""
    chain, rng = parse_chain("fp16", "t"), np.random.default_rng(0)
    deltas = [{"w": rng.normal(0, 1e-3, (4, 5)).astype(np.float32)} for _ in range(5)]
    residual, sent = {}, np.zeros((4, 5), np.float64)
    for d in deltas:
        enc, residual = encode_params(d, chain, rng, residual=residual)
        sent += decode_params(enc, chain)["w"]
        assert enc.error_norm == pytest.approx(float(np.linalg.norm(residual["w"])), rel=1e-6)
    total = np.sum([d["w"] for d in deltas], axis=0, dtype=np.float64)
    np.testing.assert_allclose(sent, total - residual["w"], atol=1e-9)
    assert 0 < np.abs(residual["w"]).max() < 1e-5


def test_a_relative_entry_decodes_to_the_base_plus_the_delta_and_counters_cross_as_they_are():
    chain = parse_chain("bf16", "t")
    base = {"w": np.ones(6, np.float32), "n": np.array(3, np.int64)}
    trained = {"w": np.ones(6, np.float32) + 1e-3, "n": np.array(4, np.int64)}
    enc, _ = encode_params(trained, chain, np.random.default_rng(0), base=base)
    assert enc.relative == {"w"} and enc["n"] is trained["n"] and enc.nbytes == 6 * 2 + 8
    out = decode_params(enc, chain, base)
    np.testing.assert_allclose(out["w"], trained["w"], rtol=1e-6)
    assert out["n"] == 4 and out["w"].dtype == np.float32
    with pytest.raises(ValueError, match="no copy"):
        decode_params(enc, chain, None)


def _ef(rounds: int):
    return small("bf16", rounds=rounds, compression={"error_feedback": True})


def test_error_feedback_residual_survives_a_checkpoint_and_resume():
    _, straight, _ = run(_ef(3))
    first = in_process_experiment(_ef(3))
    try:
        for _ in range(2):
            first.step()
        ckpt = first.checkpoint()
    finally:
        first.close()
    for c in CLIENTS:
        residual = ckpt["clients"][c]["state"][RESIDUAL_KEY]
        assert residual and max(float(np.abs(v).max()) for v in residual.values()) > 0
    resumed = in_process_experiment(_ef(3))
    lost = in_process_experiment(_ef(3))
    try:
        resumed.restore(ckpt)
        resumed.step()
        for c in CLIENTS:
            ckpt["clients"][c]["state"].pop(RESIDUAL_KEY)
        lost.restore(ckpt)
        lost.step()
    finally:
        resumed.close()
        lost.close()
    for k in straight:
        np.testing.assert_array_equal(resumed.state.params[k], straight[k], err_msg=k)
    assert any(not np.array_equal(lost.state.params[k], straight[k]) for k in straight)  # the residual matters


# --------------------------------------------------------------------------- the simulated clock
def test_a_compressed_upload_makes_the_deadline_a_float32_one_misses():
    """0.5 Mbit/s up: the tiny model's float32 upload (0.33 MB) takes 5.3 s, its bf16 one 2.6 s; deadline 4 s."""
    stragglers = {"policy": "deadline", "deadline_s": 4.0, "default_profile": "slow",
                  "profiles": {"slow": {"step_s": 0.1, "down_mbps": 1000.0, "up_mbps": 0.5, "jitter": 0.0}}}
    (plain,), _, _ = run(small("none", stragglers=stragglers), 1)
    (bf16,), _, _ = run(small("bf16", stragglers=stragglers), 1)
    assert plain[S.PARTICIPATION_ARRIVED] == 0 and plain[S.PARTICIPATION_DROPPED] == len(CLIENTS)
    assert bf16[S.PARTICIPATION_ARRIVED] == len(CLIENTS)
    model = P.nbytes(initial_params(small()))
    up_s = bf16[S.COMM_BYTES_UP] / len(CLIENTS) * 8 / 0.5e6
    assert bf16[S.TIME_SIM_ROUND_S] == pytest.approx(model * 8 / 1e9 + 0.1 + up_s, rel=1e-6)


# --------------------------------------------------------------------------- config
@pytest.mark.parametrize("fl,key,words", [
    ({"compression": {"upload": "gzip"}}, "fl.compression.upload", "unknown codec 'gzip'"),
    ({"compression": {"download": "fp16:3"}}, "fl.compression.download", "takes no argument"),
    ({"compression": {"upload": "bf16+fp16"}}, "fl.compression.upload", "leaves no float32 values"),
    ({"compression": {"upload": "none", "error_feedback": True}}, "fl.compression.error_feedback", "needs a lossy"),
    ({"compression": {"upload": "bf16"}, "privacy": {"secagg": {"enabled": True}}}, "fl.compression.upload",
     "secure aggregation"),
    ({"compression": {"upload": "bf16"}, "mode": "async"}, "fl.compression.upload", "'sync' only"),
    ({"compression": {"upload": "bf16"}, "privacy": {"dp": {"mode": "central", "noise_multiplier": 1.0}}},
     "fl.compression.upload", "central DP's noise is calibrated"),
])
def test_config_refuses_what_compression_cannot_do(fl, key, words):
    with pytest.raises(ConfigError, match=words) as exc:
        in_process_experiment(tiny_config(fl=fl))
    assert exc.value.key == key


def test_the_sweep_cli_exits_2_naming_the_option_of_an_unknown_codec(tmp_path):
    grid = write_grid(tmp_path / "g.yaml", {"fl.compression.upload": ["bf16", "zstd"]})
    rep = subprocess.run([sys.executable, "-m", "fedrsu.sweep", "--grid", str(grid), "--dry-run"], capture_output=True,
                         text=True, timeout=300, cwd=ROOT)
    assert rep.returncode == 2, rep.stderr
    assert "error:" in rep.stderr and "'fl.compression.upload': unknown codec 'zstd'" in rep.stderr
    assert "Traceback" not in rep.stderr
