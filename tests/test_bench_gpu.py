"""bench/gpu.py's own code paths on the CPU in quick mode, and without Ray, MLflow or open3d.

The GPU node has none of the three, so the device check must not import them; here they
are blocked by a meta-path finder in the child process (the ops then search densely), the
shards made beforehand as on the node.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "bench" / "gpu.py"
CAPS = ["--quick", "--device", "cpu", "--threads", "1", "--ops-points", "256", "--ops-batch", "2", "--reps", "1",
        "--points", "128", "--batches", "2", "--steps", "1", "--warmup", "1", "--fl-clients", "2", "--fl-points", "96",
        "--fl-steps", "1", "--central-s", "1", "--central-every-s", "0.5", "--central-points", "96"]
BLOCKED = ("ray", "mlflow", "open3d")

# runs bench/gpu.py as __main__ with imports of BLOCKED failing; reports what was tried and loaded
WRAPPER = f"""
import json, runpy, sys
BLOCKED, tried = {BLOCKED!r}, []
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            tried.append(name)
            raise ModuleNotFoundError(f"{{name}} is blocked by the test", name=name)
        return None
sys.meta_path.insert(0, Block())
sys.path.insert(0, {str(BENCH.parent)!r})
sys.argv = [{str(BENCH)!r}] + sys.argv[1:]
try:
    runpy.run_path({str(BENCH)!r}, run_name="__main__")
finally:
    real = sorted(n for n, m in sys.modules.items() if n.split(".")[0] in BLOCKED and m is not None
                  and not getattr(m, "__fedrsu_proxy__", False))
    print("IMPORTS " + json.dumps({{"tried": sorted(set(tried)), "loaded": real}}), file=sys.stderr)
"""


def _run(args: list[str], blocked: bool = False) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-c", WRAPPER, *args] if blocked else [sys.executable, str(BENCH), *args]
    out = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return out


def _headline(out: subprocess.CompletedProcess) -> dict:
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> str:
    """The quick run's shards, made here with open3d, as they are for the GPU node."""
    path = str(tmp_path_factory.mktemp("gpu_shards"))
    made = _headline(_run(["--quick", "--make-data", "--data-dir", path]))
    assert made["made_shards"] > 0
    return path


def test_quick_run_without_ray_mlflow_or_open3d(data_dir):
    out = _run([*CAPS, "--data-dir", data_dir], blocked=True)
    head = _headline(out)
    imports = json.loads(next(line for line in out.stderr.splitlines() if line.startswith("IMPORTS "))[8:])
    assert imports["loaded"] == []  # none of the three was loaded ...
    assert not {"ray", "mlflow"} & {n.split(".")[0] for n in imports["tried"]}  # ... and Ray and MLflow not even tried
    assert head["bench"] == "gpu" and head["device_type"] == "cpu" and head["cpu_search"] == "dense"
    assert head["sections"] == ["ops", "backbones", "fl", "central"]
    assert head["ops_check_passed"] is True
    for key in ("ops_knn_speedup", "ops_ball_speedup", "ops_fps_torch_loop_speedup", "ops_chamfer_speedup",
                "flowstep3d_tiny_bf16_pairs_per_s", "flowstep3d_tiny_fp32_pairs_per_s", "pointpwc_tiny_bf16_pairs_per_s",
                "flownet3d_tiny_bf16_pairs_per_s", "flowstep3d_goal_met", "fps_backend", "elapsed_s"):
        assert key in head, key
    assert head["fl_algorithms_ok"] == head["fl_algorithms"] == 2 and set(head["fl_loss"]) == {"fedavg", "scaffold"}
    assert head["fl_clients"] == 3
    assert head["central_curve"] and head["central_curve"][-1][0] == head["central_steps"] > 0
    assert head["central_zero_epe3d"] > 0 and head["central_epe3d"] > 0
    assert "== ops" in out.stdout and "== backbones" in out.stdout and "== fl" in out.stdout and "== central" in out.stdout


def test_ops_check_against_open3d_on_this_machine(data_dir):
    pytest.importorskip("open3d")
    head = _headline(_run([*CAPS, "--data-dir", data_dir, "--sections", "ops"]))
    assert head["cpu_search"] == "open3d" and head["ops_check_passed"] is True
    assert head["sections"] == ["ops"] and "fl_round_s" not in head


def test_missing_shards_without_open3d_is_a_clear_error(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    out = subprocess.run([sys.executable, "-c", WRAPPER, *CAPS, "--data-dir", str(tmp_path), "--sections", "central"],
                         cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode != 0 and "shards missing" in out.stderr and "--make-data" in out.stderr
