"""The sweep's console when it runs on a cluster that is already up (``--address``, and ``ray job submit``):
fedrsu's progress and table only; the actors' lines that Ray forwards to the driver (``(ServerActor pid=...)``,
Tune's checkpoint lines) only with ``--verbose``; no colour codes when the output is not a terminal.

Against a real ``ray start --head`` cluster on loopback (the ``head_node`` fixture of ``test_job_submit``: 2 CPUs,
a 200 MB object store), with a one-trial, one-round tiny sweep."""
from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from conftest import tiny_config_dict
from test_job_submit import _submit_when_agent_ready, head_node  # noqa: F401 - the one-node cluster fixture

REPO = Path(__file__).resolve().parents[1]
ESC = "\x1b["
FORWARDED = re.compile(r"\((ServerActor|ClientHost\w*|RSUClient\w*|_?[Tt]rainable\w*|fedrsu_trial\w*|\w+Actor) pid=")
pytestmark = [pytest.mark.slow, pytest.mark.cluster]


def _grid(tmp: Path) -> Path:
    base = tiny_config_dict(fl={"rounds": 1}, data={"num_points": 64}, train={"max_local_steps": 1},
                            eval={"max_pairs": 1}, runtime={"client_cpus": 0.2, "torch_threads": 1})
    path = tmp / "quiet.yaml"
    path.write_text(yaml.safe_dump({"name": "quiet", "experiment": "fedrsu-quiet", "base": base,
                                    "grid": {"fl.algorithm": ["fedavg"]}}))
    return path


def _gcs_address(head: dict, wait_s: float = 120) -> str:
    """The head's GCS address, as ``ray start --head`` prints it into its log once the head is up
    ("ray start --address='...'"; the dashboard may answer a little earlier)."""
    deadline = time.monotonic() + wait_s
    while True:
        log = (head["tmp"] / "head.log").read_text()
        found = re.search(r"--address='([0-9.]+:[0-9]+)'", log)
        if found:
            return found.group(1)
        assert time.monotonic() < deadline, f"no GCS address in the head's log after {wait_s} s:\n{log[-2000:]}"
        time.sleep(1)


def _assert_quiet(out: str) -> None:
    assert not FORWARDED.search(out), [ln for ln in out.splitlines() if FORWARDED.search(ln)][:5]
    assert "round 0: sampled" not in out and "Checkpoint successfully created" not in out
    assert ESC not in out, [ln for ln in out.splitlines() if ESC in ln][:5]
    assert "TensorBoard" not in out and "Configuration for experiment" not in out
    assert "1/1 trials finished" in out and re.search(r"done +\[0\] algorithm=fedavg", out)


def _sweep(head: dict, project: Path, *extra: str) -> str:
    cmd = [sys.executable, "-m", "fedrsu.sweep", "--grid", str(_grid(head["tmp"])), "--address", _gcs_address(head),
           "--project-dir", str(project), "--progress-interval", "1", *extra]
    proc = subprocess.run(cmd, env=head["env"], cwd=REPO, capture_output=True, text=True, timeout=900)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-4000:]
    return out


def test_a_sweep_on_a_running_cluster_shows_no_forwarded_actor_lines(head_node):  # noqa: F811 - the fixture
    _assert_quiet(_sweep(head_node, head_node["tmp"] / "p1"))
    # the same sweep as a Ray job: the job's driver output, as `ray job submit` streams it back
    tmp = head_node["tmp"]
    runtime_env = {"env_vars": {"FEDRSU_CACHE": str(tmp / "cache")}}
    # Ray's own CLI colours its lines even when its stdout is no terminal (its --log-color auto): off here, so what
    # is checked is the job's output
    cmd = [sys.executable, "-m", "ray.scripts.scripts", "job", "submit", "--log-color", "false", "--address",
           head_node["address"], "--working-dir", str(REPO), "--runtime-env-json", json.dumps(runtime_env), "--", "python", "-m", "fedrsu.sweep", "--grid",
           str(_grid(tmp)), "--tracking-uri", f"sqlite:///{tmp / 'job.db'}", "--storage", str(tmp / "job-results"),
           "--progress-interval", "1"]
    job = _submit_when_agent_ready(cmd, head_node["env"])
    out = job.stdout + job.stderr
    assert job.returncode == 0 and "succeeded" in out, out[-4000:]
    _assert_quiet(out)


def test_verbose_forwards_the_actor_lines_without_colour_codes(head_node):  # noqa: F811 - the fixture
    """The lines the default console hides are there: ``--verbose`` forwards the server actor's round lines."""
    loud = _sweep(head_node, head_node["tmp"] / "p2", "--verbose")
    assert "(ServerActor pid=" in loud and "round 0: sampled" in loud, loud[-4000:]
    coloured = [ln for ln in loud.splitlines() if ESC in ln]
    assert not coloured, coloured[:5]  # forwarded lines, fedrsu's and Ray's own ("Connected to Ray cluster ...")
