"""Availability and bandwidth traces (fl.stragglers.trace, fedrsu.fl.traces): the CSV format and its errors, the
lookups (a client's rows over its profile's, repetition after the horizon), the seeded RSU generator, both FL
modes reading them, and FedScale's traces imported through an unpickler that refuses code."""
from __future__ import annotations

import math
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fedrsu.common import tracking_schema as S
from fedrsu.config import ConfigError
from fedrsu.config.async_fl import AsyncConfig
from fedrsu.config.stragglers import LatencyProfile, StragglerConfig
from fedrsu.fl.stragglers import plan_round
from fedrsu.fl.traces import Trace, TraceBook, TraceError, from_fedscale, read_trace, rsu_trace, write_trace

from conftest import tiny_config

REPO = Path(__file__).resolve().parents[1]
A, B = "pop/00001", "pop/00002"
CSV = """target,kind,start_s,end_s,value
rural,online,0,100,
rural,online,200,1000,
rural,up_mbps,0,500,2.5
pop/00002,online,50,60,
"""


def strag(**kw) -> StragglerConfig:
    return StragglerConfig(profiles={"rural": LatencyProfile(step_s=1.0, up_mbps=5.0)}, assign={A: "rural", B: "rural"}, **kw)


def test_the_csv_format_round_trips_and_its_errors_name_the_row_and_column(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text(CSV)
    trace = read_trace(path)
    assert trace.horizon_s == 1000.0 and trace.series["rural"]["online"].starts == [0.0, 200.0]
    again = read_trace(write_trace(trace, tmp_path / "again.csv"))
    assert list(again.rows()) == list(trace.rows())
    bad = {
        "target,kind,start,end,value\n": "the first row must be the header",
        "target,kind,start_s,end_s,value\nrural,online,0,10,\nrural,offline,0,5,\n": "row 3: column kind: 'offline'",
        "target,kind,start_s,end_s,value\nrural,online,0,x,\n": "row 2: column end_s: 'x' is not a number",
        "target,kind,start_s,end_s,value\nrural,online,10,5,\n": "row 2: end_s 5 must be after start_s 10",
        "target,kind,start_s,end_s,value\nrural,up_mbps,0,5,0\n": "row 2: column value: a bandwidth must be > 0",
        "target,kind,start_s,end_s,value\nrural,online,0,nan,\n": "row 2: column end_s: 'nan' must be a finite number",
        "target,kind,start_s,end_s,value\nrural,online,0\n": "row 2: has 3 columns",
    }
    for text, message in bad.items():
        path.write_text(text)
        with pytest.raises(TraceError, match=message) as err:
            read_trace(path)
        assert str(path) in str(err.value)


def test_lookups_prefer_the_clients_rows_and_repeat_after_the_horizon(tmp_path):
    (tmp_path / "t.csv").write_text(CSV)
    book = TraceBook(strag(), 0, read_trace(tmp_path / "t.csv"))
    assert book.online_until(A, 10.0) == 100.0 and book.online_until(A, 150.0) is None  # its profile's rows
    assert book.online_until(A, 1010.0) == 1100.0  # the day repeats
    assert book.online_until(B, 10.0) is None and book.online_until(B, 55.0) == 60.0  # its own rows win
    assert book.mbps(A, "up_mbps", 10.0) == 2.5 and book.mbps(A, "up_mbps", 600.0) == 5.0  # profile's outside
    assert book.mbps(A, "down_mbps", 10.0) == 100.0
    other = StragglerConfig()
    assert TraceBook(other, 0, read_trace(tmp_path / "t.csv")).online_until("pop/00003", 150.0) == math.inf


def test_the_rsu_generator_is_seeded_and_tells_fibre_from_cellular():
    fibre, cellular = LatencyProfile(up_mbps=100.0), LatencyProfile(up_mbps=5.0)
    assert list(rsu_trace(A, cellular, 1).rows()) == list(rsu_trace(A, cellular, 1).rows())
    assert list(rsu_trace(A, cellular, 1).rows()) != list(rsu_trace(B, cellular, 1).rows())

    def online_share(t: Trace) -> float:
        s = t.series[A]["online"]
        return sum(b - a for a, b in zip(s.starts, s.ends)) / t.horizon_s

    shares = {name: np.mean([online_share(rsu_trace(A, p, seed)) for seed in range(20)])
              for name, p in (("fibre", fibre), ("cellular", cellular))}
    assert shares["fibre"] > 0.99 and 0.8 < shares["cellular"] < 0.95
    up = rsu_trace(A, cellular, 1).series[A]["up_mbps"]
    assert "up_mbps" not in rsu_trace(A, fibre, 1).series[A]
    by_hour = dict(zip([int(a // 3600) for a in up.starts], up.values))
    assert by_hour[19] == pytest.approx(1.5) and by_hour[7] == pytest.approx(5.0)  # 30 % at the evening peak
    flaky = rsu_trace(A, LatencyProfile(up_mbps=5.0, availability=0.5), 1)
    assert online_share(flaky) == pytest.approx(0.5, abs=0.2)


def test_a_synchronous_round_reads_the_trace_at_its_start(tmp_path):
    (tmp_path / "t.csv").write_text(CSV)
    book = TraceBook(strag(), 0, read_trace(tmp_path / "t.csv"))
    steps, mb = {A: 5, B: 5}, {A: 10**6, B: 10**6}
    early = plan_round(strag(), 0, 0, [A, B], steps, mb, mb, keep=2, clock_s=10.0, trace=book)
    assert A in early.train and early.dropped[B].startswith("unavailable in round 0")
    late = plan_round(strag(), 0, 0, [A, B], steps, mb, mb, keep=2, clock_s=97.0, trace=book)  # A: off at 100
    assert late.dropped[A].startswith("off line after 3.0 s of the round") and not late.train
    # the trace's 2.5 Mbit/s uplink instead of the profile's 5: the upload takes twice as long
    assert early.arrival_s[A] == pytest.approx(10**6 * 8 / 100e6 + 5.0 + 10**6 * 8 / 2.5e6)
    plain = plan_round(strag(), 0, 0, [A, B], steps, mb, mb, keep=2)
    assert set(plain.train) == {A, B}  # without a trace: the profiles' (always available) as before


def test_an_asynchronous_client_that_goes_off_line_mid_fit_is_dropped_and_never_run(tmp_path):
    from fedrsu.config import TrainConfig
    from fedrsu.fl.algorithms import build_algorithm
    from fedrsu.fl.asynchronous import AsyncServer
    from fedrsu.fl.quadratic import QuadraticFederation, QuadraticTask

    (tmp_path / "t.csv").write_text("target,kind,start_s,end_s,value\npop/00002,online,0,2.5,\npop/00002,online,50,1000,\n")
    tasks = {c: QuadraticTask(np.ones(1), np.array([float(i)]), steps_per_epoch=3) for i, c in enumerate([A, B])}
    fed = QuadraticFederation(tasks, build_algorithm("fedavg"), TrainConfig(optimizer="sgd", lr=0.1), seed=0)
    cfg = StragglerConfig(trace=str(tmp_path / "t.csv"))
    fits = []
    submit = fed.executor.submit_fit
    fed.executor.submit_fit = lambda key, client, *a: (fits.append(client), submit(key, client, *a))
    server = AsyncServer(AsyncConfig(buffer_size=1, concurrency=2), cfg, [A, B], 0, fed.algorithm, fed.executor,
                         fed.state, TraceBook(cfg, 0, read_trace(cfg.trace)))
    records = [server.step(fed.state) for _ in range(3)]
    off = [r for r in records if B in r.dropped]
    assert off and off[0].causes[B] == S.CAUSE_OFFLINE and off[0].dropped[B].startswith("off line at 2.5 s")
    assert B not in fits and all(r.arrived == [A] for r in records)  # it never ran, and never came back by 3 s


def test_the_trace_setting_is_checked(tmp_path):
    with pytest.raises(ConfigError, match=r"fl\.stragglers\.trace.*\.csv trace file"):
        tiny_config(fl={"stragglers": {"trace": "trace.txt"}})
    from fedrsu.runs.in_process import in_process_experiment

    missing = tmp_path / "none.csv"
    with pytest.raises(ConfigError, match=r"fl\.stragglers\.trace.*none\.csv.*cannot be read"):
        in_process_experiment(tiny_config(fl={"stragglers": {"trace": str(missing)}}))
    exp = in_process_experiment(tiny_config(fl={"rounds": 1, "stragglers": {"trace": "rsu"}}, train={"max_local_steps": 1}))
    exp.run()
    exp.close()


# --------------------------------------------------------------------------- FedScale
def fedscale_files(tmp_path: Path) -> tuple[Path, Path]:
    behave = {1: {"active": [0, 500], "inactive": [300, 900], "finish_time": 1000, "duration": 700},
              2: {"active": [100], "inactive": [400], "finish_time": 1000}}
    capacity = {1: {"computation": 40.0, "communication": 2500.0}, 2: {"computation": 80.0, "communication": 800.0}}
    paths = tmp_path / "client_behave_trace", tmp_path / "client_device_capacity"
    for p, obj in zip(paths, (behave, capacity)):
        p.write_bytes(pickle.dumps(obj))
    return paths


def test_fedscale_traces_convert_through_the_cli(tmp_path):
    behave, capacity = fedscale_files(tmp_path)
    out = tmp_path / "fedscale.csv"
    proc = subprocess.run([sys.executable, "-m", "fedrsu.traces", "import-fedscale", "--behave", str(behave),
                           "--capacity", str(capacity), "--out", str(out)], cwd=REPO, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    trace = read_trace(out)
    assert trace.horizon_s == 1000.0
    assert trace.series["pop/00001"]["online"].starts == [0.0, 500.0] and trace.series["pop/00001"]["online"].ends == [300.0, 900.0]
    assert trace.series["pop/00002"]["up_mbps"].values == [0.8]
    shown = subprocess.run([sys.executable, "-m", "fedrsu.traces", "show", str(out)], cwd=REPO, capture_output=True, text=True)
    assert shown.returncode == 0 and "pop/00001" in shown.stdout and "70.0% on line" in shown.stdout
    assert from_fedscale({3: {"active": [], "inactive": []}}).series == {}


class _Hostile:
    def __reduce__(self):
        return (Path.touch, (Path("/tmp/fedrsu-pwned-by-a-trace"),))


def test_a_hostile_pickle_is_refused_and_runs_nothing(tmp_path):
    marker = Path("/tmp/fedrsu-pwned-by-a-trace")
    marker.unlink(missing_ok=True)
    bad = tmp_path / "client_behave_trace"
    bad.write_bytes(pickle.dumps({1: {"active": [0], "inactive": [5], "x": _Hostile()}}))
    proc = subprocess.run([sys.executable, "-m", "fedrsu.traces", "import-fedscale", "--behave", str(bad),
                           "--out", str(tmp_path / "x.csv")], cwd=REPO, capture_output=True, text=True)
    assert proc.returncode == 2 and "is not a pickle of plain data" in proc.stderr and "refused" in proc.stderr
    assert str(bad) in proc.stderr and not marker.exists() and not (tmp_path / "x.csv").exists()
    notes = tmp_path / "numbers"
    notes.write_bytes(pickle.dumps({1: np.float64(3.0)}))  # numpy scalars name a class too: refused
    proc = subprocess.run([sys.executable, "-m", "fedrsu.traces", "import-fedscale", "--behave", str(notes),
                           "--out", str(tmp_path / "y.csv")], cwd=REPO, capture_output=True, text=True)
    assert proc.returncode == 2 and "numpy" in proc.stderr


def test_a_grid_with_a_broken_trace_fails_to_load_naming_the_row(tmp_path):
    from conftest import write_grid
    from fedrsu.runs.grid import load_grid

    (tmp_path / "t.csv").write_text("target,kind,start_s,end_s,value\nrural,online,0,ten,\n")
    grid = write_grid(tmp_path / "g.yaml", {"fl.algorithm": ["fedavg"]}, fl={"stragglers": {"trace": str(tmp_path / "t.csv")}})
    with pytest.raises(ConfigError, match=r"fl\.stragglers\.trace.*row 2: column end_s: 'ten'"):
        load_grid(grid)
