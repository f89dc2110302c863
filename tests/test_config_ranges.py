"""One rule for every numeric config key: finite, inside its declared range, a bool is no number.

Each bad value is refused when the config is built (so ``--dry-run`` and the driver refuse it
before Ray starts), with the dotted key, the allowed range and the value in one line.
"""
import subprocess
import sys
from pathlib import Path

import pytest

from fedrsu import config as C
from fedrsu.config import ConfigError, LossConfig, TrainConfig, apply_overrides, config_from_dict
from fedrsu.common.configtools import Range, range_table
from fedrsu.runs.grid import load_grid
from fedrsu.config.stragglers import LatencyProfile

from conftest import tiny_config_dict

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "sweeps" / "smoke.yaml"
CID = "ips300/PC1"

# (--set override, the key the error names, a fragment of its message)
BAD = [
    ("train.lr=.nan", "train.lr", "must be a finite number in (0, 10], got nan"),
    ("train.lr=.inf", "train.lr", "got inf"),
    ("train.lr=-.inf", "train.lr", "got -inf"),
    ("train.lr=0", "train.lr", "(0, 10]"),
    ("train.lr=11", "train.lr", "got 11"),
    ("train.lr=true", "train.lr", "got True"),
    ("train.lr=fast", "train.lr", "got 'fast'"),
    ("train.local_epochs=.inf", "train.local_epochs", "(0, 1000], got inf"),
    ("train.local_epochs=0", "train.local_epochs", "(0, 1000]"),
    ("train.weight_decay=-0.1", "train.weight_decay", "[0, 10]"),
    ("train.momentum=1.0", "train.momentum", "[0, 1)"),
    ("train.batch_size=0", "train.batch_size", "must be an integer in [1, 65536]"),
    ("train.batch_size=2.5", "train.batch_size", "must be an integer"),
    ("train.batch_size=true", "train.batch_size", "got True"),
    ("train.max_local_steps=0", "train.max_local_steps", "[1, 1000000]"),
    ("train.grad_clip=.nan", "train.grad_clip", "got nan"),
    ("train.grad_clip=0", "train.grad_clip", "(0, 1000000]"),
    ("loss.beta_ch=.nan", "loss.beta_ch", "[0, 1000], got nan"),
    ("loss.beta_reg=-1", "loss.beta_reg", "[0, 1000]"),
    ("loss.smooth_k=0", "loss.smooth_k", "[1, 1024]"),
    ("loss.smooth_k=2000", "loss.smooth_k", "got 2000"),
    ("loss.smooth_radius=.inf", "loss.smooth_radius", "(0, 1000]"),
    ("loss.ref_ball_radius=0", "loss.ref_ball_radius", "(0, 1000]"),
    ("loss.iteration_weights=[1.0, .nan]", "loss.iteration_weights[1]", "got nan"),
    ("loss.multimodal_clients=-1", "loss.multimodal_clients", "[0, 100]"),
    ("fl.rounds=0", "fl.rounds", "[1, 100000]"),
    ("fl.rounds=.inf", "fl.rounds", "must be an integer"),
    ("fl.rounds=1.5", "fl.rounds", "got 1.5"),
    ("fl.participation=0", "fl.participation", "(0, 1]"),
    ("fl.participation=.nan", "fl.participation", "got nan"),
    ("fl.eval_every=0", "fl.eval_every", "[1, 100000]"),
    ("fl.hparams.mu=.nan", "fl.hparams.mu", "must be a finite number, got nan"),
    ("fl.stragglers.deadline_s=.nan", "fl.stragglers.deadline_s", "got nan"),
    ("fl.stragglers.overselect=0.5", "fl.stragglers.overselect", "[1, 10]"),
    ("fl.stragglers.min_steps=0", "fl.stragglers.min_steps", "[1, 1000000]"),
    ("fl.stragglers.profiles={x: {availability: 1.5}}", "fl.stragglers.profiles.x.availability", "[0, 1]"),
    ("fl.stragglers.profiles={x: {jitter: .inf}}", "fl.stragglers.profiles.x.jitter", "[0, 5]"),
    ("fl.stragglers.profiles={x: {step_s: 0}}", "fl.stragglers.profiles.x.step_s", "(0, 1000000]"),
    ("runtime.client_cpus=.nan", "runtime.client_cpus", "[0.05, 1024], got nan"),
    ("runtime.client_cpus=0.0001", "runtime.client_cpus", "[0.05, 1024], got 0.0001"),
    ("runtime.client_cpus=0", "runtime.client_cpus", "[0.05, 1024]"),
    ("runtime.server_cpus=-1", "runtime.server_cpus", "[0, 1024]"),
    ("runtime.client_gpus=.nan", "runtime.client_gpus", "[0, 64]"),
    ("runtime.server_gpus=.inf", "runtime.server_gpus", "[0, 64]"),
    ("runtime.client_memory_gb=0", "runtime.client_memory_gb", "(0, 4096]"),
    ("runtime.torch_threads=0", "runtime.torch_threads", "[1, 1024]"),
    ("runtime.round_timeout_s=.nan", "runtime.round_timeout_s", "(0, 1e7], got nan"),
    ("runtime.round_timeout_s=0", "runtime.round_timeout_s", "(0, 1e7]"),
    ("runtime.round_timeout_s=1.0e+300", "runtime.round_timeout_s", "got 1e+300"),
    ("runtime.max_restarts=-1", "runtime.max_restarts", "[0, 1000]"),
    ("runtime.checkpoint_every=0", "runtime.checkpoint_every", "[1, 100000]"),
    ("runtime.max_concurrent_fits=0", "runtime.max_concurrent_fits", "[1, 10000]"),
    (f"runtime.inject.delay_s={{{CID}: .nan}}", f"runtime.inject.delay_s.{CID}", "[0, 3600], got nan"),
    (f"runtime.inject.crash={{{CID}: [-1]}}", f"runtime.inject.crash.{CID}[0]", "[0, 100000]"),
    ("eval.max_pairs=0", "eval.max_pairs", "[1, 1000000]"),
    ("eval.batch_size=.nan", "eval.batch_size", "must be an integer"),
    ("eval.tracked_share=1.0", "eval.tracked_share", "[0, 1)"),
    ("data.num_points=0", "data.num_points", "[1, 1000000]"),
    ("data.vehicle_clients=5", "data.vehicle_clients", "[0, 4]"),
    ("data.seed=-1", "data.seed", "[0, 4294967295]"),
    ("seed=.nan", "seed", "must be an integer"),
    ("seed=true", "seed", "got True"),
    ("model.options={k: .inf}", "model.options.k", "must be a finite number, got inf"),
]
assert len(BAD) >= 40


def _error_of(fn) -> ConfigError:
    with pytest.raises(ConfigError) as err:
        fn()
    return err.value


@pytest.mark.parametrize("override, key, fragment", BAD, ids=[b[0] for b in BAD])
def test_bad_value_names_key_range_and_value(override, key, fragment):
    built = _error_of(lambda: config_from_dict(apply_overrides(tiny_config_dict(), [override])))
    gridded = _error_of(lambda: load_grid(SMOKE, [override]))
    for err in (built, gridded):
        assert err.key == key
        text = str(err)
        assert text.startswith(f"config key '{key}': ") and fragment in text and "\n" not in text
    assert f"(--set {override})" in str(gridded)


CLI_SUBSET = [b for b in BAD if b[0].split("=")[0] in {
    "train.lr", "train.local_epochs", "loss.beta_ch", "runtime.round_timeout_s", "train.grad_clip",
    "runtime.client_cpus", "fl.rounds", "loss.iteration_weights", "fl.hparams.mu", "runtime.inject.delay_s"}]


@pytest.mark.parametrize("override, key, fragment", CLI_SUBSET, ids=[b[0] for b in CLI_SUBSET])
def test_cli_dry_run_refuses_with_one_line_and_status_2(override, key, fragment, capsys):
    from fedrsu.sweep import main

    assert main(["--grid", str(SMOKE), "--dry-run", "--set", override]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: config key '{key}': ") and fragment in lines[0]
    assert captured.out == ""


def test_the_issue_command_in_a_fresh_process():
    proc = subprocess.run([sys.executable, "-m", "fedrsu.sweep", "--grid", "sweeps/smoke.yaml", "--dry-run",
                           "--set", "train.lr=.nan"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr == ("error: config key 'train.lr': must be a finite number in (0, 10], got nan "
                           "(--set train.lr=.nan)\n")


def test_values_on_the_bounds_are_accepted():
    cfg = config_from_dict(apply_overrides(tiny_config_dict(), [
        f"runtime.client_cpus={C.MIN_CLIENT_CPUS}", "train.lr=10", "train.momentum=0", "eval.tracked_share=0",
        "fl.participation=1", "runtime.max_restarts=0", "data.vehicle_clients=4", "seed=4294967295",
        "runtime.round_timeout_s=1.0e+7", "loss.beta_ch=0", "train.local_epochs=0.5"]))
    assert cfg.runtime.client_cpus == C.MIN_CLIENT_CPUS and cfg.train.lr == 10.0 and cfg.seed == 2**32 - 1
    assert isinstance(cfg.train.lr, float)


def test_configs_built_in_code_follow_the_same_rule():
    assert _error_of(lambda: LossConfig(beta_ch=float("nan"))).key == "loss.beta_ch"
    assert _error_of(lambda: TrainConfig(lr=True)).key == "train.lr"
    assert _error_of(lambda: TrainConfig(batch_size=2.0)).key == "train.batch_size"
    assert _error_of(lambda: LatencyProfile(step_s=float("inf")).check("p")).key == "p.step_s"


def test_every_numeric_key_declares_a_range():
    rows = range_table(C.ExperimentConfig)
    assert len(rows) >= 45
    undeclared = [key for key, _, rng in rows if "no range" in rng]
    assert not undeclared
    assert ("train.lr", "float", "(0, 10]") in rows and ("runtime.client_cpus", "float", "[0.05, 1024]") in rows


def test_min_client_cpus_matches_the_resource_planner():
    from actors import resources

    assert resources.MIN_CLIENT_CPUS == C.MIN_CLIENT_CPUS


def test_range_parsing_and_display():
    assert str(Range.parse("(0, 10]")) == "(0, 10]" and str(Range.parse("[0.05, inf)")) == ">= 0.05"
    assert 10 in Range.parse("(0, 10]") and 0 not in Range.parse("(0, 10]") and 1 not in Range.parse("[0, 1)")
    for text in ("0, 10", "(10, 0]", "[nan, 1]"):
        with pytest.raises(ValueError):
            Range.parse(text)
