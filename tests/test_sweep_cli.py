"""The sweep CLI without starting Ray: validation errors name the key, dry runs show trials and resources."""
from pathlib import Path

from conftest import write_grid

REPO = Path(__file__).resolve().parents[1]


def test_cli_rejects_a_bad_grid_with_the_key_named(tmp_path, capsys):
    from fedrsu.sweep import main

    grid = write_grid(tmp_path / "bad.yaml", {"fl.algorithm": ["fedavg", "fedavgg"]})
    assert main(["--grid", str(grid), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert "fl.algorithm" in err and "fedavgg" in err and "trial 1" in err
    good = write_grid(tmp_path / "good.yaml", {"fl.algorithm": ["fedavg", "central"], "fl.participation": [1.0, 0.5]})
    assert main(["--grid", str(good), "--dry-run", "--num-cpus", "2"]) == 0
    out = capsys.readouterr().out
    # central at 0.5 repeats central at 1.0 (one pooled client): dropped with a note
    assert "3 trials" in out and out.count("reserves") == 3 and "1 at once" in out
    assert "note: dropped 1 trial that repeats another exactly: algorithm=central_participation=0.5" in out
    assert main(["--grid", str(REPO / "sweeps" / "paper_gfl.yaml"), "--preset", "laptop", "--set", "seed=0", "--dry-run",
                 "--cluster-cpus", "64,64"]) == 0
    out = capsys.readouterr().out
    assert "14 trials" in out and "preset 'laptop'" in out and "flowstep3d/tiny rounds=8" in out and "excluded:" in out
    assert main(["--grid", str(good), "--resume", "--project-dir", str(tmp_path)]) == 2
    assert "no sweep of grid 't' to resume" in capsys.readouterr().err



def test_resume_of_another_grids_sweep_is_refused_naming_both(tmp_path, capsys):
    from actors.sweep_driver import SweepState
    from fedrsu.runs.grid import load_grid
    from fedrsu.sweep import main

    ran = load_grid(write_grid(tmp_path / "a.yaml", {"seed": [0]}, name="a"))
    sweep_dir = tmp_path / "ray_results" / "a-1"
    sweep_dir.mkdir(parents=True)
    SweepState(ran.path, "a", None, [], "fp", ["t0"], f"sqlite:///{tmp_path}/m.db", "1", "run", [2.0],
               grid_source=ran.source).save(sweep_dir)
    other = write_grid(tmp_path / "b.yaml", {"seed": [0]}, name="b")
    assert main(["--grid", str(other), "--resume", str(sweep_dir), "--project-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and f"{sweep_dir} is a sweep of grid 'a' ({ran.path}), not of grid 'b' ({other})" in err
    assert f"resume it with --grid {ran.path} --resume {sweep_dir}" in err


def test_dry_run_plans_gpus_next_to_cpus(tmp_path, capsys):
    import pytest

    from fedrsu.sweep import main

    grid = write_grid(tmp_path / "g.yaml", {"fl.algorithm": ["fedavg", "local"]})
    assert main(["--grid", str(grid), "--dry-run", "--cluster-cpus", "16,16", "--cluster-gpus", "1,1"]) == 0
    out = capsys.readouterr().out
    assert "GPUs [1.0, 1.0]" in out and out.count("client_gpus=0.5 ") == 2  # 4 client actors share the 2 GPUs
    assert out.count("reserves 4.05 CPU, 2 GPU") == 2 and out.count("clients train 2 at a time; 1 at once") == 2  # derived shares: one fit per GPU
    assert "object store of a local Ray: 512 MiB" in out
    assert main(["--grid", str(grid), "--dry-run", "--cluster-cpus", "16,16", "--cluster-gpus", "1,1",
                 "--set", "runtime.client_gpus=0.25"]) == 0
    out = capsys.readouterr().out
    assert out.count("reserves 4.05 CPU, 1 GPU") == 2 and "2 at once" in out  # a GPU per trial: one trial per node
    assert out.count("clients train 4 at a time") == 2  # chosen shares: every client holds its slot
    assert main(["--grid", str(grid), "--dry-run", "--cluster-cpus", "16,16", "--set", "runtime.device=cuda"]) == 2
    assert "runtime.device" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:
        main(["--grid", str(grid), "--dry-run", "--cluster-cpus", "16,16", "--cluster-gpus", "1"])
    assert exit_.value.code == 2 and "one GPU count per node" in capsys.readouterr().err


def test_help_names_every_option():
    from fedrsu.sweep import build_parser

    text = build_parser().format_help()
    for flag in ("--grid", "--preset", "--set", "--dry-run", "--cluster-cpus", "--cluster-gpus", "--address", "--num-cpus", "--max-concurrent",
                 "--max-failures", "--resume", "--tracking-uri", "--storage", "--project-dir", "--register-model",
                 "--progress-interval", "--allow-unauthenticated-ray"):
        assert flag in text
    assert "Ctrl+C" in text and "exit status" in text


def test_progress_block_counts_trials_tune_has_not_created_yet():
    from actors.progress import TrialLine, status_block

    lines = [TrialLine("[0] algorithm=fedavg", "TERMINATED", 4, {"round": 3}),
             TrialLine("[1] algorithm=local", "RUNNING", 4, {"round": 1, "train/loss": 2.5, "seen/epe3d": 0.41234,
                                                             "time/round_s": 3.21}),
             TrialLine("[2] algorithm=central", "PENDING", 4)]
    text = status_block("g", 3725, lines, total=6)
    head, *running = text.splitlines()
    assert head == "[g 01:02:05] trials: 1 done, 1 running, 4 pending, 0 failed (of 6)"
    assert running == [f"  {'[1] algorithm=local':<48} round 2/4  train/loss 2.5  seen/epe3d 0.4123  3.2 s/round"]
