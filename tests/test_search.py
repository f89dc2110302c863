"""Ray Tune past grids (a grid's search: section, fedrsu.runs.search and actors.search): the section's checks, the
validation split (never a training or test pair), real Tune searches on the quadratic known-answer task (the grid
and TPE searchers find the learning rate the closed form says is best; ASHA stops the bad trials at its rungs),
and on the RSU task: a search then its reruns tracked in MLflow, a population-based-training clone that continues
from its donor's round checkpoint, and a search killed mid-way that resumes without repeating a trial."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from fedrsu.common import tracking_schema as S
from fedrsu.config import ConfigError

from conftest import tiny_config, tiny_config_dict

REPO = Path(__file__).resolve().parents[1]
SEARCH = {"metric": "val/seen/loss", "mode": "min", "num_samples": 2, "space": {"train.lr": {"loguniform": [1e-4, 1e-2]}}}
# the RSU searches test the search, not the actors: one client actor hosts every client, so a trial's start (and a
# PBT trial's every restart) is two actor processes (server and host), not one per client
ONE_HOST = {"clients_per_actor": 8, "torch_threads": 1}


def grid_file(path: Path, search: dict | None = None, axes: dict | None = None, then=None, **sections) -> Path:
    """A grid of the tiny config; a ``runtime`` section replaces the tiny one (which is left out otherwise)."""
    runtime = sections.pop("runtime", None)
    base = tiny_config_dict(**{"data": {"val_share": 0.3}, **sections})
    base.pop("runtime")
    if runtime:
        base["runtime"] = runtime
    data = {"name": path.stem, "experiment": f"fedrsu-{path.stem}", "base": base,
            "grid": axes or {"fl.algorithm": ["fedavg", "fedprox"]}}
    if search is not None:
        data["search"] = search
    if then is not None:
        data["then"] = then
    path.write_text(yaml.safe_dump(data))
    return path


# --------------------------------------------------------------------------- the section
def test_a_search_section_loads_and_its_mistakes_name_their_key(tmp_path):
    from fedrsu.runs.grid import load_grid

    search = {**SEARCH, "searcher": "grid", "space": {
        "train.lr": {"choice": [1e-3, 1e-2]}, "fl.hparams.mu": {"loguniform": [1e-3, 1e-1], "when": {"fl.algorithm": "fedprox"}}}}
    grid = load_grid(grid_file(tmp_path / "g.yaml", search, then={"seeds": [0, 1]}))
    fedavg, fedprox = grid.trials()
    assert [d.key for d in grid.search.dims_for(fedavg.axes)] == ["train.lr"]
    assert sorted(d.key for d in grid.search.dims_for(fedprox.axes)) == ["fl.hparams.mu", "train.lr"]
    assert grid.search.trials_per_point(fedavg.axes) == 4 and grid.search.then_seeds == (0, 1)  # 2 choices x 2 samples
    bad = [
        ({**SEARCH, "metric": "seen/epe3d"}, {}, r"search\.metric.*validation metric.*test split"),
        ({**SEARCH, "searcher": "bayes"}, {}, r"search\.searcher.*random, grid, tpe"),
        ({**SEARCH, "scheduler": {"type": "hyperband"}}, {}, r"search\.scheduler\.type"),
        ({**SEARCH, "scheduler": {"type": "asha", "grace_period": 0}}, {}, r"search\.scheduler\.grace_period"),
        ({**SEARCH, "space": {"train.lr": {"loguniform": [0, 1]}}}, {}, r"search\.space\.train\.lr\.loguniform.*low > 0"),
        ({**SEARCH, "space": {"train.lr": {"uniform": [1e-3, 1e-2], "when": {"seed": 1}}}}, {}, r"when\.seed.*not a grid axis"),
        ({**SEARCH, "space": {"train.batch_size": {"uniform": [1, 4]}}}, {}, r"search\.space\.train\.batch_size.*1\.0.*does not fit"),
        ({**SEARCH, "space": {"fl.algorithm": {"choice": ["fedavg"]}}}, {}, r"search\.space\.fl\.algorithm.*grid axis"),
        (SEARCH, {"data": {"val_share": 0.0}}, r"data\.val_share.*search\.metric"),
        ({**SEARCH, "nsamples": 3}, {}, r"search\.nsamples.*unknown key"),
    ]
    for search, sections, message in bad:
        with pytest.raises(ConfigError, match=message):
            load_grid(grid_file(tmp_path / "b.yaml", search, **sections))
    with pytest.raises(ConfigError, match=r"then.*needs a search"):
        load_grid(grid_file(tmp_path / "t.yaml", None, then={"seeds": [0]}))


def test_the_dry_run_shows_the_search_and_its_largest_number_of_trial_rounds():
    proc = subprocess.run([sys.executable, "-m", "fedrsu.sweep", "--grid", "sweeps/tune_smoke.yaml", "--dry-run"],
                          cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "search: val/seen/loss (min), random searcher (seed 0), 3 samples per grid point, scheduler ASHA" in out
    assert "fl.hparams.mu: loguniform[0.001, 0.1] when fl.algorithm=fedprox" in out
    assert "at most 18 trial rounds searching" in out and "then 12 rerunning the best configurations with seeds [0, 1]" in out


def test_the_validation_split_is_disjoint_from_the_training_and_test_pairs_of_every_client():
    from fedrsu.fl.algorithms import build_algorithm
    from fedrsu.fl.plan import plan_clients
    from fedrsu.rsu.client import RSUClient

    for algorithm in ("fedavg", "central"):
        cfg = tiny_config(data={"val_share": 0.3}, fl={"algorithm": algorithm})
        alg = build_algorithm(algorithm)
        clients = [RSUClient(s, cfg, alg) for s in plan_clients(cfg, alg).specs]
        holders = [c for c in clients if c.spec.val_source]
        assert sorted(c.spec.val_source for c in holders) == sorted(cfg.data.clients)  # every seen client, no unseen
        trained = [p.pc1 for c in clients for p in c.train_pairs]
        for c in holders:
            assert len(c.val_pairs) >= 1
            for v in c.val_pairs:
                assert not any(np.array_equal(v.pc1, t) for t in trained)  # never trained on, by any client
                assert not any(np.array_equal(v.pc1, t.pc1) for o in clients for t in o.test_pairs)  # never a test pair
        again = [RSUClient(s, cfg, alg) for s in plan_clients(cfg, alg).specs]
        assert [[p.pair_id for p in c.val_pairs] for c in again] == [[p.pair_id for p in c.val_pairs] for c in clients]
    cfg, alg = tiny_config(), build_algorithm("fedavg")
    plain = {s.client_id: RSUClient(s, cfg, alg) for s in plan_clients(cfg, alg).specs}
    split_cfg = tiny_config(data={"val_share": 0.3})
    for s in plan_clients(split_cfg, alg).specs:
        if s.trains:  # the held-out pairs and the ones left to train on are the client's whole training split
            c = RSUClient(s, split_cfg, alg)
            assert len(c.train_pairs) + len(c.val_pairs) == len(plain[s.client_id].train_pairs) and not plain[s.client_id].val_pairs


# --------------------------------------------------------------------------- real Tune searches, the quadratic task
def quadratic_search(tmp_path, spec, rounds: int = 4):
    """A real Tune search of ``spec``'s dimensions over a one-client quadratic task, f(x) = (x - 2)^2 / 2, one SGD
    step a round from x = 0: after R rounds f = 2 (1 - lr)^(2R), so lr = 1 is the best (f = 0)."""
    from ray import tune

    from actors.search import make_scheduler, make_searcher, search_space
    from actors.trial import SEARCH_KEY

    def trainable(config):
        from fedrsu.config import TrainConfig
        from fedrsu.fl.algorithms import build_algorithm
        from fedrsu.fl.quadratic import QuadraticFederation, QuadraticTask

        task = QuadraticTask(np.ones(1), np.array([2.0]))
        lr = config[SEARCH_KEY]["train.lr"]
        fed = QuadraticFederation({"pop/00000": task}, build_algorithm("fedavg"), TrainConfig(optimizer="sgd", lr=lr), seed=0)
        for r in range(rounds):
            fed.run(1)
            tune.report({spec.metric: task.value(fed.x), S.ROUNDS_DONE: r + 1, S.RUN_DONE: float(r + 1 == rounds)})

    tuner = tune.Tuner(trainable, param_space={SEARCH_KEY: search_space(list(spec.space), spec.searcher)},
                       tune_config=tune.TuneConfig(metric=spec.metric, mode=spec.mode, num_samples=spec.num_samples,
                                                   search_alg=make_searcher(spec, 0), max_concurrent_trials=2,
                                                   scheduler=make_scheduler(spec, rounds, list(spec.space)),
                                                   reuse_actors=True),
                       run_config=tune.RunConfig(name="q", storage_path=str(tmp_path / "tune"), verbose=0))
    return list(tuner.fit())


def _spec(space: dict, **kw):
    from fedrsu.runs.search import load_search

    return load_search({"metric": "val/seen/loss", "mode": "min", "space": space, **kw}, {}, None, "test")


@pytest.mark.slow
def test_grid_and_tpe_searches_find_the_learning_rate_the_closed_form_says(ray_local, tmp_path):
    from actors.trial import SEARCH_KEY

    grid = quadratic_search(tmp_path / "g", _spec({"train.lr": {"choice": [0.2, 0.5, 1.0, 1.5, 1.8]}}, searcher="grid"))
    best = min(grid, key=lambda r: r.metrics["val/seen/loss"])
    assert len(grid) == 5 and best.config[SEARCH_KEY]["train.lr"] == 1.0 and best.metrics["val/seen/loss"] == 0.0
    tpe = quadratic_search(tmp_path / "t", _spec({"train.lr": {"loguniform": [0.05, 1.95]}}, searcher="tpe",
                                                  num_samples=24, seed=3))
    best = min(tpe, key=lambda r: r.metrics["val/seen/loss"])
    # f(lr) = 2 (1 - lr)^8, near 1 after TPE's 10 random start-up trials
    assert len(tpe) == 24 and 0.8 < best.config[SEARCH_KEY]["train.lr"] < 1.2


@pytest.mark.slow
def test_asha_stops_the_bad_trials_at_its_rungs(ray_local, tmp_path):
    from actors.trial import SEARCH_KEY

    lrs = [0.05, 0.1, 0.2, 0.4, 1.0, 1.9]
    results = quadratic_search(tmp_path, _spec({"train.lr": {"choice": lrs}}, searcher="grid",
                                               scheduler={"type": "asha", "grace_period": 1, "reduction_factor": 2}), rounds=8)
    ran = {r.config[SEARCH_KEY]["train.lr"]: int(r.metrics[S.ROUNDS_DONE]) for r in results}
    assert ran[1.0] == 8  # the best one is never stopped
    stopped = {lr: n for lr, n in ran.items() if n < 8}
    assert stopped and set(stopped.values()) <= {1, 2, 4}  # rungs: 1 round, then x2
    assert sum(ran.values()) < 8 * len(lrs)


# --------------------------------------------------------------------------- on the RSU task, through the sweep
def children(uri: str, experiment: str):
    from mlflow.tracking import MlflowClient

    client = MlflowClient(uri)
    exp = client.get_experiment_by_name(experiment)
    return client, ([] if exp is None else [r for r in client.search_runs([exp.experiment_id])
                                            if r.data.tags.get(S.TAG_KIND) == S.KIND_TRIAL])


@pytest.mark.slow
def test_a_search_then_its_reruns_are_child_runs_with_their_values(ray_local, tmp_path):
    from actors.sweep_driver import run_sweep

    search = {**SEARCH, "scheduler": {"type": "asha", "grace_period": 1, "reduction_factor": 2}}
    grid = grid_file(tmp_path / "tune.yaml", search, axes={"fl.algorithm": ["fedavg"]}, fl={"rounds": 2},
                     train={"max_local_steps": 1}, eval={"max_pairs": 1}, runtime={**ONE_HOST, "client_cpus": 0.3})
    result = run_sweep(grid, project_dir=tmp_path, then_seeds=(1,))
    assert result.errors == [] and not result.interrupted and result.num_trials == 3
    client, runs = children(result.tracking_uri, "fedrsu-tune")
    search_runs = [r for r in runs if r.data.tags[S.TAG_PHASE] == S.PHASE_SEARCH]
    (rerun,) = [r for r in runs if r.data.tags[S.TAG_PHASE] == S.PHASE_THEN]
    assert len(search_runs) == 2 and all(r.info.status == "FINISHED" for r in runs), [
        (r.data.tags.get(S.TAG_PHASE), r.info.status, r.data.tags.get(S.TAG_STOPPED_EARLY)) for r in runs]
    sampled = [yaml.safe_load(r.data.tags[S.TAG_SAMPLED]) for r in search_runs]
    assert all(1e-4 <= s["train.lr"] <= 1e-2 and float(r.data.params["train.lr"]) == s["train.lr"]
               for s, r in zip(sampled, search_runs))
    tuned = yaml.safe_load(rerun.data.tags[S.TAG_TUNED])
    best = min(search_runs, key=lambda r: r.data.metrics["val/seen/loss"] if S.TAG_STOPPED_EARLY not in r.data.tags else 9)
    assert tuned == yaml.safe_load(best.data.tags[S.TAG_SAMPLED]) and rerun.data.params["seed"] == "1"
    assert rerun.data.metrics["summary/rounds"] == 2.0 and "seen/epe3d" in rerun.data.metrics
    parent = client.get_run(result.parent_run_id)
    assert parent.data.metrics[S.SEARCH_TRIALS] == 2 and parent.data.metrics[S.SEARCH_ROUNDS_FULL] == 4
    assert parent.data.metrics[S.SEARCH_ROUNDS_RUN] == sum(
        int(r.data.tags.get(S.TAG_STOPPED_EARLY, 2)) for r in search_runs)
    # the report: its tables read the rerun and name the chosen value; the search's own figures are there
    from dashboards.report import build_report

    report = build_report(result.tracking_uri, ["fedrsu-tune"], tmp_path / "report", flow=False, data_stats=False)
    assert f"tuned lr={tuned['train.lr']:.3g}" in report.markdown.read_text()
    names = {p.name for p in report.figures}
    assert any(n.endswith("_search_values.png") for n in names) and any(n.endswith("_search_curves.png") for n in names)


@pytest.mark.slow
def test_a_pbt_clone_continues_from_its_donors_round_checkpoint(ray_local, tmp_path):
    from actors.sweep_driver import run_sweep

    # two trials, a learning rate that trains and one too small to change the model, so that either way round one
    # of them is the worse at a perturbation while the other has a checkpoint (a clone, whichever trial starts
    # first: with two similar rates, the second trial doing better at both rounds clones nothing)
    search = {**SEARCH, "num_samples": 1, "searcher": "grid", "space": {"train.lr": {"choice": [1e-3, 1e-9]}},
              "scheduler": {"type": "pbt", "perturbation_interval": 1, "quantile_fraction": 0.5}}
    grid = grid_file(tmp_path / "pbt.yaml", search, axes={"fl.algorithm": ["fedavg"]}, fl={"rounds": 2},
                     train={"max_local_steps": 1}, eval={"max_pairs": 1}, runtime={**ONE_HOST, "client_cpus": 1.5})
    # one trial at a time (each reserves 1.55 of the 2 CPUs), on purpose: PBT pauses a trial at its perturbation while
    # the other waits, which gives the donor the checkpoint a clone exploits (two at once rank each other before
    # either has one: nothing is cloned). By resources, not --max-concurrent: with that Tune would not create the
    # second trial until the first ends, and a trial with none pending is never paused
    result = run_sweep(grid, project_dir=tmp_path)
    assert result.errors == [] and not result.interrupted
    client, runs = children(result.tracking_uri, "fedrsu-pbt")
    clones = [r for r in runs if S.TAG_PBT_DONOR in r.data.tags]
    assert clones, "PBT never cloned a trial"
    assert all(r.info.status == "FINISHED" and S.TAG_STOPPED_EARLY not in r.data.tags for r in runs)  # paused, not stopped
    by_trial = {r.data.tags[S.TAG_TRIAL_ID]: r for r in runs}
    for clone in clones:
        donor = by_trial[clone.data.tags[S.TAG_PBT_DONOR]]
        at = int(clone.data.tags[S.TAG_PBT_ROUND])
        restored = dict((m.step, m.value) for m in client.get_metric_history(clone.info.run_id, S.mlflow_metric_name(S.RESTORED_WEIGHTS_SUM)))
        written = dict((m.step, m.value) for m in client.get_metric_history(donor.info.run_id, S.mlflow_metric_name(S.CHECKPOINT_WEIGHTS_SUM)))
        assert restored[at] == written[at - 1]  # the weights of the donor's checkpoint after round at-1, exactly


@pytest.mark.slow
def test_a_search_killed_midway_resumes_without_repeating_a_trial(ray_local, ray_local_join, tmp_path):
    from actors.sweep_driver import run_sweep

    search = {**SEARCH, "num_samples": 2, "searcher": "tpe"}
    grid = grid_file(tmp_path / "kill.yaml", search, axes={"fl.algorithm": ["fedavg"]}, fl={"rounds": 2},
                     train={"max_local_steps": 1}, eval={"max_pairs": 1}, runtime=ONE_HOST)
    uri = f"sqlite:///{tmp_path.resolve()}/mlflow.db"
    # the killed sweep joins the session's Ray (the resume below runs on it too): a Ray of its own would only add its
    # start and its stop
    proc = subprocess.Popen([sys.executable, "-m", "fedrsu.sweep", "--grid", str(grid), "--project-dir", str(tmp_path),
                             *ray_local_join["address"], "--max-concurrent", "1", "--progress-interval", "5"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path,
                            env=ray_local_join["env"])
    try:
        deadline = time.monotonic() + 400
        while time.monotonic() < deadline:
            assert proc.poll() is None, proc.communicate()[0][-3000:]
            try:
                _, runs = children(uri, "fedrsu-kill")
            except Exception:  # noqa: BLE001 - the store may still be being created by the driver
                runs = []
            if any(r.info.status == "FINISHED" for r in runs):
                break
            time.sleep(0.5)
        os.kill(proc.pid, signal.SIGINT)
        out, _ = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, out[-3000:]
    _, before = children(uri, "fedrsu-kill")
    finished = {r.info.run_id: r.info.end_time for r in before if r.info.status == "FINISHED"}
    assert len(finished) == 1
    assert all(r.info.status == "KILLED" for r in before if r.info.run_id not in finished)  # none left RUNNING
    result = run_sweep(grid, project_dir=tmp_path, resume=True, progress_interval_s=5)
    assert result.errors == [] and not result.interrupted
    _, after = children(uri, "fedrsu-kill")
    assert len({r.data.tags[S.TAG_TRIAL_ID] for r in after}) == 2  # the searcher went on to its 2 samples, no more
    assert all(r.info.status == "FINISHED" for r in after)
    assert all(r.info.end_time == finished[r.info.run_id] for r in after if r.info.run_id in finished)  # not rerun
