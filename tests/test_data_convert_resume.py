"""Converter reruns (issue 18, item 2): interrupted, killed, sources replaced or touched, options or
converter version changed, bad options. Every input is a real sample file (``np.save`` of a dict,
as released; the real RSU-SF sample where available) in a temp tree; every rerun must equal a
fresh conversion and say what it redid and why."""
import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fedrsu.data.__main__ import main
from fedrsu.data.rsusf.convert import (CONVERTER_VERSION, LOCK_NAME, REPORT_NAME, STAGING, ConvertOptionError,
                                       convert)
from fedrsu.data.shards import read_shard, read_shard_schema, shard_path, write_shard

REAL_SAMPLE = Path("/work/shared/realdata/fedrsu_example/000000.npy")
REPO = Path(__file__).resolve().parents[1]
TRAIN = ("lumpi/client3", "train")
CAM = ("dair_v2x/yizhuang06", "train")
TEST = ("campus/rsu1", "test")


def save(path: Path, d: dict) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.save(path, np.array(d, dtype=object), allow_pickle=True)
    return path


def cloud(rng, n):
    return rng.normal(0, 10, (n, 3)).astype(np.float32)


def plain(seed, n=40):
    rng = np.random.default_rng(seed)
    return {"pc1": cloud(rng, n), "pc2": cloud(rng, n + 5)}


def with_gt(seed, n=30):
    rng = np.random.default_rng(seed)
    return {"pc1": cloud(rng, n), "pc2": cloud(rng, n + 2), "flow": cloud(rng, n),
            "mask1_tracks_flow": np.arange(0, n, 3), "mask2_tracks_flow": np.arange(1, n, 4)}


def camera(seed, n=25):
    rng = np.random.default_rng(seed)
    optical = np.c_[rng.normal(0, 2, (n, 2)), np.arange(n) % 5 != 0].astype(np.float32)
    return {"pc1": cloud(rng, n), "pc2": cloud(rng, n + 1), "lidar_to_next_cam": np.eye(4)[:3],
            "next_cam_intrinstic": np.eye(3), "cam_mask": np.arange(n) % 7 != 0,
            "cam_coords": rng.uniform(0, 1000, (n, 2)), "flow": optical}


@pytest.fixture
def tree(tmp_path) -> Path:
    """A release tree: 9 training files (4 chunks of 2 + 1), 3 camera files, 3 test files."""
    root = tmp_path / "RSU-SF"
    for i in range(9):
        save(root / "LUMPI" / "client3" / "train" / f"{i:06d}.npy", plain(i))
    for i in range(3):
        save(root / "Dair-V2X" / "yizhuang06" / "train_cam" / f"{i:06d}_{i + 1:06d}.npy", camera(100 + i))
        save(root / "Campus" / "rsu1" / "test" / f"{i:06d}.npy", with_gt(200 + i))
    return root


def train_dir(root: Path) -> Path:
    return root / "LUMPI" / "client3" / "train"


def run(src, dst, **kw):
    return convert(src, dst, progress=False, chunk=2, **kw)


def actions(report, key=TRAIN):
    return next(r.actions for r in report.splits if (r.client_id, r.split) == key)


def split(report, key=TRAIN):
    return next(r for r in report.splits if (r.client_id, r.split) == key)


def assert_same_shards(a: Path, b: Path):
    """Every shard under ``a`` equals the one under ``b``: pairs, arrays and metadata; reports agree."""
    shards_a = sorted(p.relative_to(a) for p in a.rglob("*.parquet") if STAGING not in p.parts)
    shards_b = sorted(p.relative_to(b) for p in b.rglob("*.parquet") if STAGING not in p.parts)
    assert shards_a == shards_b and shards_a
    for rel in shards_a:
        x, y = read_shard(a / rel), read_shard(b / rel)
        assert x.meta == y.meta, rel
        assert [p.pair_id for p in x.pairs] == [p.pair_id for p in y.pairs], rel
        for p, q in zip(x.pairs, y.pairs):
            for name, value in p.array_fields().items():
                other = q.array_fields()[name]
                assert (value is None) == (other is None) and (value is None or np.array_equal(value, other)), (rel, name)
    ra, rb = json.loads((a / REPORT_NAME).read_text()), json.loads((b / REPORT_NAME).read_text())
    strip = [{k: v for k, v in s.items() if k not in ("actions", "status")} for s in ra["splits"]]
    assert strip == [{k: v for k, v in s.items() if k not in ("actions", "status")} for s in rb["splits"]]
    assert ra["skipped"] == rb["skipped"]


def assert_clean(dst: Path):
    """No staging area and no temp file left behind."""
    assert not (dst / STAGING).exists()
    assert not [p for p in dst.rglob(".tmp-*")]


def test_interrupted_then_rerun_resumes_and_equals_a_fresh_conversion(tree, tmp_path):
    dst = tmp_path / "dst"
    seen = []

    def stop_after_chunk_2(source, k, record):
        seen.append((source.client_id, k))
        if source.client_id == TRAIN[0] and k == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run(tree, dst, on_chunk=stop_after_chunk_2)
    assert not shard_path(dst, *TRAIN[:1], TRAIN[1]).exists(), "no shard before every chunk is done"
    staged = sorted(p.name for p in (dst / STAGING / "lumpi" / "client3" / "train").iterdir())
    assert staged == [f"part-{k:05d}.{ext}" for k in range(3) for ext in ("json", "parquet")]
    report = run(tree, dst)
    assert actions(report) == ["resume chunks 0-2: finished by an interrupted run", "convert chunks 3-4: no shard yet"]
    assert actions(report, CAM) == ["skip all 2 chunks: current"]  # finished before the interruption
    assert split(report).pairs == 9
    run(tree, tmp_path / "fresh")
    assert_same_shards(dst, tmp_path / "fresh")
    assert_clean(dst)
    again = run(tree, dst)
    assert {r.status for r in again.splits} == {"up to date"}
    assert actions(again) == ["skip all 5 chunks: current"]


def test_replaced_truncated_source_is_redone_and_the_count_matches_a_fresh_run(tree, tmp_path):
    """The issue: a truncated file ('corrupt pickle') replaced by a good copy after an interruption."""
    victim = train_dir(tree) / "000005.npy"
    if REAL_SAMPLE.exists():  # the released sample, as the issue used it
        shutil.copy(REAL_SAMPLE, victim)
    good = victim.read_bytes()
    victim.write_bytes(good[: len(good) // 2])
    dst = tmp_path / "dst"

    def stop_after_chunk_3(source, k, record):
        if source.client_id == TRAIN[0] and k == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run(tree, dst, on_chunk=stop_after_chunk_3)
    victim.write_bytes(good)
    report = run(tree, dst)
    assert actions(report) == ["resume chunks 0-1: finished by an interrupted run",
                               f"redo chunk 2: source 000005.npy changed (size {len(good) // 2} -> {len(good)})",
                               "resume chunk 3: finished by an interrupted run",
                               "convert chunk 4: no shard yet"]
    assert split(report).skipped == [] and split(report).pairs == 9
    fresh = run(tree, tmp_path / "fresh")
    assert split(fresh).pairs == 9
    assert_same_shards(dst, tmp_path / "fresh")
    assert actions(run(tree, dst)) == ["skip all 5 chunks: current"]

    # the same after a finished run: the skip holds only while the file is unchanged
    victim.write_bytes(good[: len(good) // 2])
    broken = run(tree, dst)
    assert actions(broken) == ["skip chunks 0-1: current",
                               f"redo chunk 2: source 000005.npy changed (size {len(good)} -> {len(good) // 2})",
                               "skip chunks 3-4: current"]
    (path, why), = split(broken).skipped
    assert Path(path) == victim and why.startswith("corrupt pickle") and split(broken).pairs == 8
    assert actions(run(tree, dst)) == ["skip all 5 chunks: current"], "a current skip is kept"
    victim.write_bytes(good)
    fixed = run(tree, dst)
    assert split(fixed).pairs == 9 and split(fixed).skipped == []
    assert actions(fixed)[1] == f"redo chunk 2: source 000005.npy changed (size {len(good) // 2} -> {len(good)})"
    run(tree, tmp_path / "fresh2")  # the victim's mtime is new
    assert_same_shards(dst, tmp_path / "fresh2")


KILL_SCRIPT = """
import os, signal, sys
from fedrsu.data.rsusf.convert import convert

def kill(source, k, record):
    if source.client_id == "lumpi/client3" and k == 1:
        os.kill(os.getpid(), signal.SIGKILL)

convert(sys.argv[1], sys.argv[2], progress=False, chunk=2, on_chunk=kill)
"""


def test_kill_9_mid_conversion_then_rerun_equals_fresh(tree, tmp_path):
    dst = tmp_path / "dst"
    proc = subprocess.run([sys.executable, "-c", KILL_SCRIPT, str(tree), str(dst)], cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert not shard_path(dst, *TRAIN).exists() and not (dst / REPORT_NAME).exists()
    report = run(tree, dst)
    assert actions(report) == ["resume chunks 0-1: finished by an interrupted run", "convert chunks 2-4: no shard yet"]
    run(tree, tmp_path / "fresh")
    assert_same_shards(dst, tmp_path / "fresh")
    assert_clean(dst)


FSIZE_SCRIPT = """
import resource, signal, sys
from fedrsu.data.rsusf.convert import convert

limit = int(sys.argv[3])
signal.signal(signal.SIGXFSZ, signal.SIG_DFL)  # Python ignores it; the kernel is to kill the writer
resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))  # SIGXFSZ kills the writer past this size
convert(sys.argv[1], sys.argv[2], progress=False, chunk=2, dataset="lumpi")
"""


def test_killed_while_writing_the_shard_leaves_nothing_a_rerun_accepts(tmp_path):
    """A process killed while writing the merged shard (file size limit -> SIGXFSZ) leaves only a
    temp file; the rerun removes it, reuses the staged chunks and equals a fresh conversion."""
    src = tmp_path / "lumpi"
    for i in range(8):
        save(src / "client3" / "train" / f"{i:06d}.npy", plain(i, n=6000))
    sizes = []
    convert(src, tmp_path / "fresh", dataset="lumpi", progress=False, chunk=2,
            on_chunk=lambda s, k, r: sizes.append((tmp_path / "fresh" / STAGING / s.client_id / s.split
                                                  / f"part-{k:05d}.parquet").stat().st_size))
    final = shard_path(tmp_path / "fresh", *TRAIN).stat().st_size
    assert final > 1.5 * max(sizes) and max(sizes) > 100_000
    dst = tmp_path / "dst"
    proc = subprocess.run([sys.executable, "-c", FSIZE_SCRIPT, str(src), str(dst), str((max(sizes) + final) // 2)],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == -signal.SIGXFSZ, proc.stderr
    out = shard_path(dst, *TRAIN)
    assert not out.exists()
    leftovers = list(out.parent.glob(".tmp-*.parquet"))
    assert len(leftovers) == 1 and 0 < leftovers[0].stat().st_size < final, "a half-written temp file"
    report = convert(src, dst, dataset="lumpi", progress=False, chunk=2)
    assert actions(report) == ["removed 1 temporary file of an interrupted run",
                               "resume all 4 chunks: finished by an interrupted run"]
    assert_same_shards(dst, tmp_path / "fresh")
    assert_clean(dst)


def test_half_written_or_unrecorded_parts_are_not_accepted(tree, tmp_path):
    dst = tmp_path / "dst"

    def stop_after_chunk_2(source, k, record):
        if source.client_id == TRAIN[0] and k == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run(tree, dst, on_chunk=stop_after_chunk_2)
    staging = dst / STAGING / "lumpi" / "client3" / "train"
    part1 = staging / "part-00001.parquet"
    part1.write_bytes(part1.read_bytes()[:-100])  # cut short: its record's digest no longer matches
    (staging / "part-00002.json").unlink()  # killed between writing the part and its record
    report = run(tree, dst)
    assert actions(report) == ["resume chunk 0: finished by an interrupted run",
                               "redo chunk 1: its staged part part-00001.parquet is missing or differs from its record",
                               "convert chunks 2-4: no shard yet"]
    run(tree, tmp_path / "fresh")
    assert_same_shards(dst, tmp_path / "fresh")


def test_a_damaged_or_tampered_shard_is_rewritten(tree, tmp_path):
    dst = tmp_path / "dst"
    run(tree, dst)
    run(tree, tmp_path / "fresh")
    out = shard_path(dst, *TRAIN)
    good = out.read_bytes()
    out.write_bytes(good[: len(good) // 2])
    report = run(tree, dst)
    assert len(actions(report)) == 1 and actions(report)[0].startswith("redo all 5 chunks: the existing shard is unreadable")
    assert_same_shards(dst, tmp_path / "fresh")

    shard = read_shard(out)  # a record edited without its digest
    meta = {**shard.meta, "chunks": shard.meta["chunks"][:-1]}
    write_shard(out, shard.pairs, client=shard.client, split=shard.split, meta=meta)
    assert actions(run(tree, dst)) == ["redo all 5 chunks: the existing shard's record is incomplete or does not "
                                       "match its digest"]
    shard = read_shard(out)  # pairs that are not those the record lists (digest intact)
    write_shard(out, shard.pairs[1:] + shard.pairs[:1], client=shard.client, split=shard.split, meta=shard.meta)
    (train_dir(tree) / "000008.npy").write_bytes((train_dir(tree) / "000007.npy").read_bytes())
    report = run(tree, dst)
    assert actions(report) == ["redo chunks 0-3: the existing shard fails its checks (its pairs of chunk 0 are "
                               "not those its record lists)", "redo chunk 4: source 000008.npy changed (content)"]
    run(tree, tmp_path / "fresh2")
    assert_same_shards(dst, tmp_path / "fresh2")


def test_option_change_redoes_everything_and_equals_a_fresh_conversion(tree, tmp_path):
    dst = tmp_path / "dst"
    run(tree, dst)
    before = read_shard(shard_path(dst, *CAM))
    report = run(tree, dst, alpha=0.7)
    assert actions(report) == ["redo all 5 chunks: option alpha changed 2.0 -> 0.7"]
    assert actions(report, CAM) == ["redo all 2 chunks: option alpha changed 2.0 -> 0.7"]
    assert actions(report, TEST) == ["redo all 2 chunks: option alpha changed 2.0 -> 0.7"]
    after = read_shard(shard_path(dst, *CAM))
    assert after.meta["static_prob_alpha"] == 0.7 and after.meta["options"]["alpha"] == 0.7
    assert not np.array_equal(before.pairs[0].static_prob, after.pairs[0].static_prob)
    run(tree, tmp_path / "fresh", alpha=0.7)
    assert_same_shards(dst, tmp_path / "fresh")
    assert actions(run(tree, dst, alpha=0.7)) == ["skip all 5 chunks: current"]

    ignore = run(tree, dst, alpha=0.7, camera="ignore")
    assert actions(ignore) == ["redo all 5 chunks: option camera changed prefer -> ignore"]
    assert [r.client_id for r in ignore.splits] == [TRAIN[0], TEST[0]], "no plain train split for yizhuang06"
    cam_dir = tree / "Dair-V2X" / "yizhuang06" / "train_cam"
    assert ignore.removed == [(str(shard_path(dst, *CAM)), f"its source {cam_dir} is not converted with these "
                                                          "options (camera split ignored (--camera ignore))")]
    assert not shard_path(dst, *CAM).exists(), "no shard of the other options is left behind"
    run(tree, tmp_path / "fresh_ignore", alpha=0.7, camera="ignore")
    assert_same_shards(dst, tmp_path / "fresh_ignore")
    shutil.rmtree(tree / "Campus")
    gone = run(tree, dst, alpha=0.7, camera="ignore")
    assert gone.removed == [(str(shard_path(dst, *TEST)), f"its source {tree / 'Campus' / 'rsu1' / 'test'} is gone")]


def test_converter_version_change_redoes_everything(tree, tmp_path):
    dst = tmp_path / "dst"
    run(tree, dst)
    out = shard_path(dst, *TRAIN)
    shard = read_shard(out)
    # the shard as the previous converter wrote it: a listing digest, no converter version, no records
    listing = {k: shard.meta[k] for k in ("source", "source_dir", "pairs", "skipped", "camera", "static_prob_alpha")}
    write_shard(out, shard.pairs, client=shard.client, split=shard.split, meta={**listing, "source_digest": "0" * 64})
    report = run(tree, dst)
    assert actions(report) == [f"redo all 5 chunks: converter version changed unknown -> {CONVERTER_VERSION}"]
    assert read_shard_schema(out)[2]["converter_version"] == CONVERTER_VERSION
    write_shard(out, shard.pairs, client=shard.client, split=shard.split,
                meta={**shard.meta, "converter_version": CONVERTER_VERSION - 1})
    assert actions(run(tree, dst)) == [f"redo all 5 chunks: converter version changed {CONVERTER_VERSION - 1} -> "
                                       f"{CONVERTER_VERSION}"]
    run(tree, tmp_path / "fresh")
    assert_same_shards(dst, tmp_path / "fresh")


def test_touched_file_is_rehashed_and_kept(tree, tmp_path):
    """mtime changed, content not: re-hashed, kept, and its record refreshed (no re-hash next time)."""
    dst = tmp_path / "dst"
    run(tree, dst)
    out = shard_path(dst, *TRAIN)
    rows_before = [p.pc1.copy() for p in read_shard(out).pairs]
    f = train_dir(tree) / "000003.npy"
    st = f.stat()
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns + 5_000_000_000))
    report = run(tree, dst)
    assert split(report).status == "up to date"
    assert actions(report) == ["skip chunk 0: current", "skip chunk 1: current (000003.npy touched, content unchanged)",
                               "skip chunks 2-4: current",
                               "refreshed the recorded mtimes of 000003.npy (content unchanged)"]
    recorded = {s[0]: s for c in read_shard_schema(out)[2]["chunks"] for s in c["sources"]}
    assert recorded["000003.npy"][2] == f.stat().st_mtime_ns
    assert actions(run(tree, dst)) == ["skip all 5 chunks: current"]
    assert all(np.array_equal(a, p.pc1) for a, p in zip(rows_before, read_shard(out).pairs))

    # same size and same mtime, other content: taken as unchanged unless --rehash (documented)
    other = plain(99)
    save(f, other)
    assert f.stat().st_size == st.st_size
    os.utime(f, ns=(st.st_atime_ns, recorded["000003.npy"][2]))
    assert actions(run(tree, dst)) == ["skip all 5 chunks: current"]
    redone = run(tree, dst, rehash=True)
    assert actions(redone) == ["skip chunk 0: current", "redo chunk 1: source 000003.npy changed (content)",
                               "skip chunks 2-4: current"]
    assert np.array_equal(read_shard(out).pairs[3].pc1, other["pc1"])
    run(tree, tmp_path / "fresh")
    assert_same_shards(dst, tmp_path / "fresh")


def test_added_removed_and_emptied_splits(tree, tmp_path):
    dst = tmp_path / "dst"
    run(tree, dst)
    save(train_dir(tree) / "000009.npy", plain(9))
    report = run(tree, dst)
    assert actions(report) == ["skip chunks 0-3: current", "redo chunk 4: files differ (added 000009.npy)"]
    assert split(report).pairs == 10
    for i in (8, 9):
        (train_dir(tree) / f"{i:06d}.npy").unlink()
    report = run(tree, dst)
    assert actions(report) == ["skip all 4 chunks: current", "drop chunk 4: files removed (000008.npy, 000009.npy)"]
    assert len(read_shard(shard_path(dst, *TRAIN)).pairs) == 8
    run(tree, tmp_path / "fresh")
    assert_same_shards(dst, tmp_path / "fresh")
    for f in train_dir(tree).iterdir():  # every file of the split broken: its old shard must go
        f.write_bytes(b"\x80\x04garbage")
    report = run(tree, dst)
    assert split(report).status == "empty" and split(report).pairs == 0
    assert actions(report)[-1] == f"removed the previous shard {shard_path(dst, *TRAIN)}: no valid pairs left"
    assert not shard_path(dst, *TRAIN).exists()


@pytest.mark.parametrize("argv, message", [
    (["--alpha", "nan"], "error: option '--alpha': must be a finite number in (0, 1000], got nan"),
    (["--alpha", "-5"], "error: option '--alpha': must be a finite number in (0, 1000], got -5.0"),
    (["--alpha", "inf"], "error: option '--alpha': must be a finite number in (0, 1000], got inf"),
    (["--alpha", "0"], "error: option '--alpha': must be a finite number in (0, 1000], got 0.0"),
    (["--dataset", "kitti"], "error: --dataset 'kitti': unknown dataset; known: campus, dair_v2x, ips300, lumpi, vehicle"),
])
def test_bad_option_exits_2_and_writes_nothing(tree, tmp_path, capsys, argv, message):
    dst = tmp_path / "dst"
    assert main(["convert", "--src", str(tree), "--dst", str(dst), "--quiet", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith(message) and err.count("\n") == 1, err
    assert not dst.exists()


def test_bad_option_on_a_rerun_keeps_the_shards(tree, tmp_path, capsys):
    dst = tmp_path / "dst"
    assert main(["convert", "--src", str(tree), "--dst", str(dst), "--quiet"]) == 0
    before = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in dst.rglob("*") if p.is_file()}
    assert main(["convert", "--src", str(tree), "--dst", str(dst), "--quiet", "--alpha", "nan"]) == 2
    assert {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in dst.rglob("*") if p.is_file()} == before
    with pytest.raises(ConvertOptionError, match="--alpha -5.0"):
        convert(tree, dst, alpha=-5)
    with pytest.raises(ConvertOptionError, match=r"--alpha 'x': not a number"):
        convert(tree, dst, alpha="x")


def test_bad_paths_exit_2_and_write_nothing(tree, tmp_path, capsys):
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    cases = [
        ([str(tmp_path / "nowhere"), str(tmp_path / "d1")], f"error: --src '{tmp_path / 'nowhere'}' does not exist"),
        ([str(a_file), str(tmp_path / "d2")], f"error: --src '{a_file}' is not a directory"),
        ([str(tree), str(a_file)], f"error: --dst '{a_file}' exists and is not a directory"),
        ([str(tree), str(a_file / "sub")], f"error: --dst '{a_file / 'sub'}' cannot be created: '{a_file}' is a file"),
        ([str(tree), str(tree / "shards")], f"error: --dst '{tree / 'shards'}' is inside --src '{tree}'"),
    ]
    for (src, dst), message in cases:
        assert main(["convert", "--src", src, "--dst", dst, "--quiet"]) == 2
        err = capsys.readouterr().err
        assert err.startswith(message) and err.count("\n") == 1, err
    assert not (tmp_path / "d1").exists() and not (tmp_path / "d2").exists() and not (tree / "shards").exists()
    assert a_file.read_text() == "x"
    with pytest.raises(SystemExit) as exc:  # not a number at all: argparse's own error, status 2
        main(["convert", "--src", str(tree), "--dst", str(tmp_path / "d3"), "--alpha", "abc"])
    assert exc.value.code == 2 and "argument --alpha: invalid float value: 'abc'" in capsys.readouterr().err


def test_a_second_conversion_into_the_same_destination_is_refused(tree, tmp_path, capsys):
    dst = tmp_path / "dst"
    dst.mkdir()
    with open(dst / LOCK_NAME, "a+") as held:  # as a running conversion holds it
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert main(["convert", "--src", str(tree), "--dst", str(dst), "--quiet"]) == 2
        assert "is being written by another conversion" in capsys.readouterr().err
    assert sorted(p.name for p in dst.iterdir()) == [LOCK_NAME]
    assert main(["convert", "--src", str(tree), "--dst", str(dst), "--quiet"]) == 0


def test_cli_rerun_prints_what_it_redid(tree, tmp_path, capsys):
    dst = tmp_path / "dst"
    assert main(["convert", "--src", str(tree), "--dst", str(dst), "--quiet"]) == 0
    first = capsys.readouterr().out
    assert "lumpi/client3 train: convert chunk 0: no shard yet" in first
    assert main(["convert", "--src", str(tree), "--dst", str(dst), "--quiet", "--alpha", "0.5"]) == 0
    out = capsys.readouterr().out
    assert "dair_v2x/yizhuang06 train: redo chunk 0: option alpha changed 2.0 -> 0.5" in out
    assert main(["convert", "--src", str(tree), "--dst", str(dst), "--alpha", "0.5"]) == 0
    captured = capsys.readouterr()
    assert "lumpi/client3 train: skip chunk 0: current" in captured.out
    assert "lumpi/client3 train: skip chunk 0: current" in captured.err  # also as it happens, with the progress
    report = json.loads((dst / REPORT_NAME).read_text())
    assert report["options"] == {"alpha": 0.5, "camera": "prefer"} and report["converter_version"] == CONVERTER_VERSION
    assert [s["actions"] for s in report["splits"]] == [["skip chunk 0: current"]] * 3
