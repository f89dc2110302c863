"""The released-layout converter: every key variant, every skip reason, resume, the CLI, the real sample."""
import json
import os
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest

from fedrsu.data.__main__ import main
from fedrsu.data.rsusf.convert import REPORT_NAME, convert
from fedrsu.data.rsusf.layout import dataset_of, discover
from fedrsu.data.shards import read_shard

REAL_SAMPLE = Path("/work/shared/realdata/fedrsu_example/000000.npy")
RNG = np.random.default_rng(0)


def cloud(n, cols=3):
    return RNG.normal(0, 10, (n, cols)).astype(np.float32)


def save(path: Path, d) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.save(path, np.array(d, dtype=object), allow_pickle=True)
    return path


def eval_sample(n1=40, n2=50, bool_masks=False):
    m1, m2 = np.arange(0, n1, 3), np.arange(1, n2, 4)
    if bool_masks:
        b1, b2 = np.zeros(n1, bool), np.zeros(n2, bool)
        b1[m1], b2[m2] = True, True
        m1, m2 = b1, b2
    return {"pc1": cloud(n1), "pc2": cloud(n2), "flow": cloud(n1), "mask1_tracks_flow": m1, "mask2_tracks_flow": m2}


def camera_sample(n1=30, flow_cols=3, spelling="next_cam_intrinstic"):
    optical = np.zeros((n1, flow_cols), np.float32)
    optical[:, :2] = RNG.normal(0, 2, (n1, 2))
    if flow_cols == 3:
        optical[:, 2] = (np.arange(n1) % 5 != 0)
    return {"pc1": cloud(n1), "pc2": cloud(n1 + 3), "lidar_to_next_cam": np.eye(4)[:3], spelling: np.eye(3),
            "cam_mask": np.arange(n1) % 7 != 0, "cam_coords": RNG.uniform(0, 1000, (n1, 2)), "flow": optical}


class Evil:
    def __reduce__(self):
        return (os.system, ("touch /tmp/fedrsu_pwned",))


@pytest.fixture
def rsusf(tmp_path) -> Path:
    root = tmp_path / "RSU-SF"
    dair = root / "Dair-V2X" / "yizhuang02"
    save(dair / "train" / "000000.npy", {"pc1": cloud(60), "pc2": cloud(55)})
    save(dair / "train" / "000001.npy", {"pc1": cloud(60, 4), "pc2": cloud(61, 5)})  # xyz + intensity
    save(dair / "test" / "000000.npy", eval_sample())
    save(dair / "test" / "000001.npy", eval_sample(bool_masks=True))
    save(dair / "test" / "000002.npy", {"pc1": cloud(10), "pc2": cloud(10)})  # no ground truth
    bad = eval_sample()
    bad["mask1_tracks_flow"] = np.array([0, 99])
    save(dair / "test" / "000003.npy", bad)
    save(dair / "test" / "000004.npy", {**eval_sample(), "flow": cloud(7)})  # wrong flow length
    (dair / "test" / "README.txt").write_text("not a sample")
    save(dair / "val_cam" / "000000.npy", camera_sample())
    cam = root / "Dair-V2X" / "yizhuang06"
    save(cam / "train" / "000000.npy", {"pc1": cloud(20), "pc2": cloud(20)})
    save(cam / "train_cam" / "000000_000001.npy", camera_sample())
    save(cam / "train_cam" / "000001_000002.npy", camera_sample(flow_cols=2, spelling="next_cam_intrinsic"))
    missing = camera_sample()
    del missing["cam_coords"]
    save(cam / "train_cam" / "000002_000003.npy", missing)
    lumpi = root / "LUMPI" / "client3" / "train"
    save(lumpi / "000000.npy", {"pc1": cloud(30), "pc2": cloud(30)})
    nan = cloud(30)
    nan[4, 1] = np.nan
    save(lumpi / "000001.npy", {"pc1": nan, "pc2": cloud(30)})
    save(lumpi / "000002.npy", {"pc1": cloud(30)})  # no pc2
    save(lumpi / "000003.npy", {"pc1": Evil(), "pc2": cloud(3)})
    np.save(lumpi / "000004.npy", cloud(12))  # a plain array, not a dict
    (lumpi / "000005.npy").write_bytes(b"\x93NUMPY garbage")
    with open(lumpi / "000006.npy", "wb") as f:  # a bare pickle of a dict
        pickle.dump({"pc1": cloud(9), "pc2": cloud(8)}, f, protocol=4)
    save(root / "LUMPI" / "client9" / "train" / "000000.npy", {"pc1": cloud(5), "pc2": cloud(5)})
    save(root / "Campus" / "rsu1" / "test" / "000000.npy", eval_sample())
    save(root / "Waymo" / "seg0" / "train" / "0.npy", {"pc1": cloud(5), "pc2": cloud(5)})
    return root


def test_dataset_directory_names():
    assert [dataset_of(n) for n in ("Dair-V2X", "LUMPI", "IPS300+", "Campus", "fedbev", "vehicle", "KITTI")] == \
        ["dair_v2x", "lumpi", "ips300", "campus", "campus", "vehicle", None]


def test_convert_every_variant_and_report_every_skip(rsusf, tmp_path):
    dst = tmp_path / "shards"
    if os.path.exists("/tmp/fedrsu_pwned"):
        os.unlink("/tmp/fedrsu_pwned")
    report = convert(rsusf, dst, progress=False)
    assert not os.path.exists("/tmp/fedrsu_pwned"), "the malicious pickle never ran"
    got = {(r.client_id, r.split): r.pairs for r in report.splits}
    assert got == {("dair_v2x/yizhuang02", "train"): 2, ("dair_v2x/yizhuang02", "test"): 2,
                   ("dair_v2x/yizhuang06", "train"): 2, ("lumpi/client3", "train"): 2, ("campus/rsu1", "test"): 1}
    assert [(r.client_id, r.split) for r in report.splits] == [  # catalogue order, then train/val/test
        ("dair_v2x/yizhuang02", "train"), ("dair_v2x/yizhuang02", "test"), ("dair_v2x/yizhuang06", "train"),
        ("lumpi/client3", "train"), ("campus/rsu1", "test")]
    skipped = report.all_skipped()
    why = {str(Path(p).relative_to(rsusf)): reason for p, reason in skipped}
    assert why["Dair-V2X/yizhuang02/test/000002.npy"] == "key 'flow': evaluation sample without ground-truth flow"
    assert "out of range" in why["Dair-V2X/yizhuang02/test/000003.npy"]
    assert "expected (40, 3)" in why["Dair-V2X/yizhuang02/test/000004.npy"]
    assert "not a sample file" in why["Dair-V2X/yizhuang02/test/README.txt"]
    assert "not used" in why["Dair-V2X/yizhuang02/val_cam"]
    assert why["Dair-V2X/yizhuang06/train"] == "superseded by train_cam"
    assert "key 'cam_coords'" in why["Dair-V2X/yizhuang06/train_cam/000002_000003.npy"]
    assert "NaN" in why["LUMPI/client3/train/000001.npy"]
    assert why["LUMPI/client3/train/000002.npy"] == "key 'pc2': required key is missing"
    assert "posix.system" in why["LUMPI/client3/train/000003.npy"] or "os.system" in why["LUMPI/client3/train/000003.npy"]
    assert "plain float32 array" in why["LUMPI/client3/train/000004.npy"]
    assert "corrupt .npy header" in why["LUMPI/client3/train/000005.npy"]
    assert "not a client of 'lumpi'" in why["LUMPI/client9"]
    assert "not a known RSU-SF dataset" in why["Waymo"]
    assert len(skipped) == 14
    on_disk = json.loads((dst / REPORT_NAME).read_text())
    listed = on_disk["skipped"] + [s for r in on_disk["splits"] for s in r["skipped"]]
    assert sorted(s["path"] for s in listed) == sorted(p for p, _ in skipped)
    assert not (dst / ".staging").exists()

    train = read_shard(dst / "dair_v2x" / "yizhuang02" / "train.parquet")
    assert [p.pair_id for p in train.pairs] == ["000000", "000001"]
    assert train.pairs[1].pc1.shape == (60, 3) and train.pairs[0].flow is None and train.pairs[0].static_prob is None
    test = read_shard(dst / "dair_v2x" / "yizhuang02" / "test.parquet")
    for pair in test.pairs:
        assert pair.flow.shape == (40, 3) and pair.tracked1.sum() == len(range(0, 40, 3)) and pair.tracked2.sum() == len(range(1, 50, 4))
    assert np.array_equal(test.pairs[0].tracked1, test.pairs[1].tracked1)
    cam = read_shard(dst / "dair_v2x" / "yizhuang06" / "train.parquet")
    for pair in cam.pairs:
        assert pair.static_prob.shape == (30,) and pair.flow is None
        assert np.all(pair.static_prob[~pair.static_valid] == 1.0)
    assert cam.pairs[0].static_valid.sum() < 30 and cam.meta["static_prob_alpha"] == 2.0
    assert read_shard(dst / "lumpi" / "client3" / "train.parquet").pairs[1].pair_id == "000006"


def test_static_probability_from_optical_flow_values(tmp_path):
    src = tmp_path / "src"
    sample = camera_sample(n1=12)
    save(src / "Campus" / "rsu2" / "train_cam" / "a.npy", sample)
    convert(src, tmp_path / "dst", progress=False)
    pair = read_shard(tmp_path / "dst" / "campus" / "rsu2" / "train.parquet").pairs[0]
    valid = sample["cam_mask"] & (sample["flow"][:, 2] > 0.5)
    expected = np.where(valid, np.exp(-2.0 * np.linalg.norm(sample["flow"][:, :2], axis=1)), 1.0)
    assert np.array_equal(pair.static_valid, valid)
    np.testing.assert_allclose(pair.static_prob, expected, rtol=1e-5)


def test_camera_ignore_keeps_plain_train(rsusf, tmp_path):
    report = convert(rsusf, tmp_path / "dst", camera="ignore", progress=False)
    cam = read_shard(tmp_path / "dst" / "dair_v2x" / "yizhuang06" / "train.parquet")
    assert len(cam.pairs) == 1 and cam.pairs[0].static_prob is None
    assert any("ignored" in why for _, why in report.skipped + [s for r in report.splits for s in r.skipped])


def test_rerun_is_up_to_date_and_a_changed_listing_reconverts(rsusf, tmp_path):
    dst = tmp_path / "dst"
    convert(rsusf, dst, progress=False)
    again = convert(rsusf, dst, progress=False)
    assert {r.status for r in again.splits} == {"up to date"}
    assert {a for r in again.splits for a in r.actions} == {"skip chunk 0: current"}
    assert len(again.all_skipped()) == 14
    save(rsusf / "LUMPI" / "client3" / "train" / "000007.npy", {"pc1": cloud(4), "pc2": cloud(4)})
    third = convert(rsusf, dst, progress=False)
    status = {(r.client_id, r.split): (r.status, r.pairs) for r in third.splits}
    assert status[("lumpi/client3", "train")] == ("converted", 3)
    lumpi = next(r for r in third.splits if r.client_id == "lumpi/client3")
    assert lumpi.actions == ["redo chunk 0: files differ (added 000007.npy)"]
    assert status[("dair_v2x/yizhuang02", "test")] == ("up to date", 2)


def test_interrupted_conversion_resumes_from_finished_chunks(tmp_path):
    src = tmp_path / "src" / "IPS300+" / "PC1" / "test"
    for i in range(7):
        save(src / f"{i:06d}.npy", eval_sample(12, 14))
    finished = []

    def interrupt_after_two_chunks(source, k, record):
        finished.append((k, [s[0] for s in record["sources"]]))
        if k == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        convert(tmp_path / "src", tmp_path / "dst", progress=False, chunk=2, on_chunk=interrupt_after_two_chunks)
    assert not (tmp_path / "dst" / "ips300" / "PC1" / "test.parquet").exists()
    finished.clear()
    report = convert(tmp_path / "src", tmp_path / "dst", progress=False, chunk=2,
                     on_chunk=lambda source, k, record: finished.append((k, [s[0] for s in record["sources"]])))
    assert report.splits[0].actions == ["resume chunks 0-1: finished by an interrupted run",
                                        "convert chunks 2-3: no shard yet"], "the two finished chunks were reused"
    assert finished[2:] == [(2, ["000004.npy", "000005.npy"]), (3, ["000006.npy"])]
    shard = read_shard(tmp_path / "dst" / "ips300" / "PC1" / "test.parquet")
    assert [p.pair_id for p in shard.pairs] == [f"{i:06d}" for i in range(7)] and report.splits[0].pairs == 7


def test_single_dataset_root_and_errors(tmp_path):
    save(tmp_path / "lumpi_root" / "client0" / "train" / "x.npy", {"pc1": cloud(5), "pc2": cloud(6)})
    layout = discover(tmp_path / "lumpi_root", dataset="lumpi")
    assert [(s.client_id, s.split) for s in layout.sources] == [("lumpi/client0", "train")]
    with pytest.raises(ValueError, match="unknown dataset"):
        discover(tmp_path / "lumpi_root", dataset="kitti")
    with pytest.raises(FileNotFoundError, match="not a directory"):
        discover(tmp_path / "nowhere")


def test_cli_convert(rsusf, tmp_path, capsys):
    assert main(["convert", "--src", str(rsusf), "--dst", str(tmp_path / "out"), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "9 pairs converted, 14 entries skipped" in out and "superseded by train_cam" in out
    assert main(["convert", "--src", str(rsusf), "--dst", str(tmp_path / "out"), "--quiet", "--strict"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("error: --strict: 14 source entries skipped (the first: "), err
    assert err[0].endswith("; the report above lists them all)")
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["convert", "--src", str(empty), "--dst", str(tmp_path / "o2"), "--quiet"]) == 2
    assert capsys.readouterr().err == (f"error: no RSU-SF samples converted from --src '{empty}' (give the RSU-SF root: "
                                       "Dair-V2X/, LUMPI/, IPS300+/, Campus/, ...; or one dataset's root with --dataset)\n")


def test_cli_convert_statuses_in_a_fresh_process(rsusf, tmp_path):
    """The issue's commands: an empty tree and --strict exit 2 with an error: line, no traceback."""
    import os
    import subprocess
    import sys

    repo = Path(__file__).resolve().parents[1]
    (tmp_path / "empty").mkdir()

    def convert_cli(src: Path, *extra: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "fedrsu.data", "convert", "--src", str(src), "--dst",
                               str(tmp_path / f"out_{src.name}"), "--quiet", *extra], capture_output=True, text=True,
                              timeout=300, env={**os.environ, "PYTHONPATH": str(repo)})

    for proc in (convert_cli(tmp_path / "empty"), convert_cli(rsusf, "--strict")):
        lines = proc.stderr.splitlines()
        assert proc.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    assert convert_cli(rsusf).returncode == 0  # the same tree without --strict: its skips are reported, not fatal


def test_real_released_sample_converts(tmp_path):
    if not REAL_SAMPLE.exists():
        pytest.skip(f"real RSU-SF sample not available at {REAL_SAMPLE}")
    target = tmp_path / "src" / "Dair-V2X" / "yizhuang02" / "train" / REAL_SAMPLE.name
    target.parent.mkdir(parents=True)
    shutil.copy(REAL_SAMPLE, target)
    report = convert(tmp_path / "src", tmp_path / "dst", progress=False)
    assert report.all_skipped() == [] and report.splits[0].pairs == 1
    pair = read_shard(tmp_path / "dst" / "dair_v2x" / "yizhuang02" / "train.parquet").pairs[0]
    original = np.load(REAL_SAMPLE, allow_pickle=True).item()
    assert np.array_equal(pair.pc1, original["pc1"]) and np.array_equal(pair.pc2, original["pc2"])
    assert pair.pc1.shape == (21904, 3) and pair.pc2.shape == (21938, 3)
