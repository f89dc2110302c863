"""Grid files, scale presets and the resources every trial of every grid reserves (no Ray started)."""
from pathlib import Path

import pytest
import yaml

from fedrsu.config import ConfigError
from fedrsu.catalog import DAIR_CLIENTS, SEEN_RSU_CLIENTS, UNSEEN_RSU_CLIENTS
from fedrsu.runs.grid import available_presets, fingerprint, load_grid

REPO = Path(__file__).resolve().parents[1]
SWEEPS = REPO / "sweeps"
GRIDS = sorted(p.stem for p in SWEEPS.glob("*.yaml"))
LAPTOP, CLUSTER = [2.0], [64.0, 64.0, 32.0]


def test_the_issue_grids_and_presets_exist():
    assert {"smoke", "paper_gfl", "paper_mm_gfl", "paper_pfl", "backbones", "multimodal", "vehicles"} <= set(GRIDS)
    assert {"laptop", "paper", "smoke"} <= set(available_presets(SWEEPS))


@pytest.mark.parametrize("name", GRIDS)
@pytest.mark.parametrize("preset", [None, "laptop", "paper"])
def test_every_grid_expands_and_every_trial_fits_laptop_and_cluster(name, preset):
    from actors.launch import num_client_actors
    from actors.sweep_driver import copies_that_fit
    from actors.resources import derive_resources

    grid = load_grid(SWEEPS / f"{name}.yaml", preset=preset)
    trials = grid.trials()
    assert trials and len({t.name for t in trials}) == len(trials)
    assert [t.index for t in trials] == list(range(len(trials)))
    for t in trials:
        for cpus in (LAPTOP, CLUSTER):
            n = num_client_actors(t.config, cpus)  # client actors (hosts) on these nodes
            res = derive_resources(t.config, n, cpus)
            assert len(res.bundles) == n + 2  # empty head (the idle trial) + server + one per client actor
            assert res.total_cpus <= sum(cpus) + 1e-9
            assert copies_that_fit(res.bundles[1:], cpus) >= 1
        if preset == "paper":
            c = t.config
            assert (c.fl.rounds, c.train.local_epochs, c.train.batch_size, c.train.lr, c.train.optimizer) == (50, 1.0, 32, 4e-4, "adam")
            assert c.model.preset == "paper"
        if preset == "laptop":
            assert t.config.model.preset == "tiny" and t.config.fl.rounds <= 10 and t.config.data.num_points <= 512


def test_paper_gfl_is_table3():
    grid = load_grid(SWEEPS / "paper_gfl.yaml")
    algos = ["central", "local", "fedavg", "fedavgm", "fedprox", "scaffold", "fednova", "fedadam"]
    assert grid.axes["fl.algorithm"] == algos and grid.axes["fl.participation"] == [1.0, 0.5]
    assert len(grid.axes["seed"]) >= 2  # mean +- std over seeds
    trials = grid.trials()
    assert len(trials) == (len(algos) * 2 - 2) * len(grid.axes["seed"])  # Central and Local run once (full)
    assert not [t for t in trials if t.config.fl.algorithm in ("central", "local") and t.config.fl.participation < 1]
    for t in trials:
        assert t.config.data.clients == SEEN_RSU_CLIENTS and t.config.data.unseen_clients == UNSEEN_RSU_CLIENTS
        assert t.config.model.backbone == "flowstep3d" and t.config.loss.multimodal_clients == 0


def test_paper_mm_gfl_is_table2():
    trials = load_grid(SWEEPS / "paper_mm_gfl.yaml", ["seed=0"]).trials()
    rows = sorted((t.config.fl.algorithm, t.config.loss.multimodal_clients, t.config.fl.participation) for t in trials)
    assert rows == [("central", 0, 1.0), ("fedavg", 0, 0.5), ("fedavg", 0, 1.0), ("fedavg", 7, 0.5), ("fedavg", 7, 1.0),
                    ("local", 0, 1.0), ("local", 7, 1.0)]
    assert load_grid(SWEEPS / "paper_mm_gfl.yaml").experiment == load_grid(SWEEPS / "paper_gfl.yaml").experiment


def test_dair_grids_match_tables_5_to_8():
    pfl = load_grid(SWEEPS / "paper_pfl.yaml").trials()
    assert {t.config.fl.algorithm for t in pfl} == {"central", "local", "fedavg", "fedavg_ft", "fedprox", "fedprox_ft",
                                                    "ditto", "fedper", "fedrep", "pfedme", "pfedgraph"}
    mm = load_grid(SWEEPS / "multimodal.yaml").trials()
    assert sorted({t.config.loss.multimodal_clients for t in mm}) == [0, 1, 3, 5, 7]
    assert {t.config.loss.multimodal_clients for t in mm if t.config.fl.algorithm == "central"} == {0, 7}
    veh = load_grid(SWEEPS / "vehicles.yaml").trials()
    assert sorted({t.config.data.vehicle_clients for t in veh}) == [0, 1, 2, 3, 4]
    assert {t.config.data.vehicle_clients for t in veh if t.config.fl.algorithm == "central"} == {0, 4}
    bb = load_grid(SWEEPS / "backbones.yaml").trials()
    assert {t.config.model.backbone for t in bb} == {"flowstep3d", "pointpwc", "flownet3d"}
    assert {(t.config.fl.algorithm, t.config.loss.multimodal_clients) for t in bb} == {("fedavg", 7)}
    for t in pfl + mm + veh + bb:
        assert t.config.data.clients == DAIR_CLIENTS and t.config.data.unseen_clients == ()


def test_smoke_grid_stays_small():
    grid = load_grid(SWEEPS / "smoke.yaml")
    trials = grid.trials()
    assert len(trials) == 5  # Central at participation 0.6 repeats Central at 1.0 (one pooled client): dropped
    assert [(t.index, t.config.fl.algorithm, t.config.fl.participation) for t in trials] == [
        (0, "fedavg", 1.0), (1, "fedavg", 0.6), (2, "local", 1.0), (3, "local", 0.6), (4, "central", 1.0)]
    assert [(d.name, d.twin) for d in grid.dropped] == [("algorithm=central_participation=0.6",
                                                         "algorithm=central_participation=1")]
    for t in trials:
        c = t.config
        assert (c.model.preset, c.fl.rounds, c.data.num_points, c.data.synthetic_size) == ("tiny", 3, 512, "smoke")
        assert len(c.data.clients) == 5


def _write(tmp_path: Path, grid: dict, presets: dict | None = None) -> Path:
    for name, body in (presets or {}).items():
        (tmp_path / "presets").mkdir(exist_ok=True)
        (tmp_path / "presets" / f"{name}.yaml").write_text(yaml.safe_dump(body))
    path = tmp_path / "g.yaml"
    path.write_text(yaml.safe_dump(grid))
    return path


BASE = {"data": {"clients": ["dair_v2x/yizhuang02", "ips300/PC1"], "unseen_clients": ["campus/rsu1"]}}
SMALL = {"config": {"fl": {"rounds": 2}, "data": {"num_points": 128}, "model": {"preset": "tiny"}}}
BIG = {"config": {"fl": {"rounds": 9}, "data": {"num_points": 1024}}}


def test_precedence_preset_base_axes_overrides(tmp_path):
    path = _write(tmp_path, {"name": "g", "preset": "small", "base": BASE,
                             "grid": {"fl.algorithm": ["fedavg", "local"], "seed": [0, 1]}}, {"small": SMALL, "big": BIG})
    grid = load_grid(path)
    assert grid.preset.name == "small" and len(grid.trials()) == 4
    assert {t.config.fl.rounds for t in grid.trials()} == {2}
    big = load_grid(path, preset="big")
    assert {(t.config.fl.rounds, t.config.data.num_points) for t in big.trials()} == {(9, 1024)}
    over = load_grid(path, ["fl.rounds=3", "seed=1"])
    assert [t.name for t in over.trials()] == ["algorithm=fedavg_seed=1", "algorithm=local_seed=1"]
    assert {t.config.fl.rounds for t in over.trials()} == {3}
    assert fingerprint(grid.trials()) == fingerprint(load_grid(path).trials())
    assert fingerprint(grid.trials()) != fingerprint(over.trials())


def test_preset_errors_name_the_key(tmp_path):
    clash = _write(tmp_path, {"preset": "small", "base": {**BASE, "fl": {"rounds": 7}}, "grid": {"seed": [0]}}, {"small": SMALL})
    with pytest.raises(ConfigError, match="also set by preset 'small'") as exc:
        load_grid(clash)
    assert exc.value.key == "base.fl.rounds"
    missing = _write(tmp_path, {"preset": "huge", "base": BASE, "grid": {"seed": [0]}})
    with pytest.raises(ConfigError, match="unknown preset 'huge'.*known presets: small"):
        load_grid(missing)
    _write(tmp_path, {}, {"typo": {"config": {"fl": {"roundz": 2}}}})
    with pytest.raises(ConfigError, match="typo.yaml") as exc:
        load_grid(_write(tmp_path, {"preset": "typo", "base": BASE, "grid": {"seed": [0]}}))
    assert exc.value.key == "fl.roundz"


def test_exclude_is_validated_and_applied(tmp_path):
    axes = {"fl.algorithm": ["fedavg", "central"], "fl.participation": [1.0, 0.5]}
    ok = _write(tmp_path, {"base": BASE, "grid": axes, "exclude": [{"fl.algorithm": "central", "fl.participation": 0.5}]})
    assert [t.name for t in load_grid(ok).trials()] == [
        "algorithm=fedavg_participation=1", "algorithm=fedavg_participation=0.5", "algorithm=central_participation=1"]
    bad_key = _write(tmp_path, {"base": BASE, "grid": axes, "exclude": [{"seed": 0}]})
    with pytest.raises(ConfigError, match="not a grid axis") as exc:
        load_grid(bad_key)
    assert exc.value.key == "exclude[0].seed"
    bad_value = _write(tmp_path, {"base": BASE, "grid": axes, "exclude": [{"fl.algorithm": "centrall"}]})
    with pytest.raises(ConfigError, match="not on the axis"):
        load_grid(bad_value)
    everything = _write(tmp_path, {"base": BASE, "grid": {"seed": [0]}, "exclude": [{"seed": 0}]})
    with pytest.raises(ConfigError, match="every trial"):
        load_grid(everything)


def test_copies_that_fit_packs_bundles_into_nodes():
    from actors.sweep_driver import copies_that_fit

    assert copies_that_fit([{"CPU": 1.0}] * 4, [8.0]) == 2
    assert copies_that_fit([{"CPU": 3.0}, {"CPU": 3.0}], [4.0, 4.0]) == 1  # 3 + 3 never share a 4-CPU node
    assert copies_that_fit([{"CPU": 0.05}] + [{"CPU": 0.11}] * 17, [2.0]) == 1
    assert copies_that_fit([{"CPU": 5.0}], [4.0]) == 0


@pytest.mark.parametrize("name", GRIDS)
@pytest.mark.parametrize("preset", available_presets(SWEEPS))
def test_every_shipped_grid_loads_with_every_preset(name, preset):
    trials = load_grid(SWEEPS / f"{name}.yaml", preset=preset).trials()
    assert trials and all(len(t.name) <= 150 and "/" not in t.name for t in trials)


def _raw(tmp_path: Path, text: str, name: str = "g.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _grid_error(path: Path) -> ConfigError:
    with pytest.raises(ConfigError) as exc:
        load_grid(path)
    assert str(path) in str(exc.value)  # every grid-file error names the file
    return exc.value


def test_an_empty_or_shapeless_grid_file_is_an_error_naming_the_file(tmp_path, capsys):
    from fedrsu.sweep import main

    for text in ("", "# only a comment\n", "---\n"):
        assert "empty grid file" in str(_grid_error(_raw(tmp_path, text)))
    assert "top level must be a mapping" in str(_grid_error(_raw(tmp_path, "- 1\n- 2\n")))
    assert "top level must be a mapping" in str(_grid_error(_raw(tmp_path, "just words\n")))
    assert _grid_error(_write(tmp_path, {"name": "g", "base": BASE})).key == "grid"  # no axes: not an all-defaults run
    assert _grid_error(_write(tmp_path, {"name": "g", "base": BASE, "grid": {}})).key == "grid"
    assert _grid_error(_write(tmp_path, {"name": "g", "base": BASE, "grid": ["seed"]})).key == "grid"
    assert _grid_error(_write(tmp_path, {"name": "g", "base": [1], "grid": {"seed": [0]}})).key == "base"
    assert _grid_error(_write(tmp_path, {"name": "g", "base": BASE, "grid": {"seed": [0]}, "tags": ["a"]})).key == "tags"
    assert _grid_error(_write(tmp_path, {"name": 5, "base": BASE, "grid": {"seed": [0]}})).key == "name"
    assert _grid_error(_write(tmp_path, {"nmae": "g", "base": BASE, "grid": {"seed": [0]}})).key == "nmae"
    empty = _raw(tmp_path, "")
    assert main(["--grid", str(empty), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and str(empty) in err


@pytest.mark.parametrize("name", ["../../x", "a/b", "..", ".hidden", "a\x00b", "a b", "x" * 65, "-flag", "a..b", "é"])
def test_grid_names_must_be_safe_directory_names(tmp_path, name):
    err = _grid_error(_write(tmp_path, {"name": name, "base": BASE, "grid": {"seed": [0]}}))
    assert err.key == "name" and "not a safe directory name" in str(err)


def test_a_traversing_grid_name_stops_the_cli_before_anything_is_written(tmp_path, capsys):
    from fedrsu.sweep import main

    grid = _write(tmp_path, {"name": "../../x", "base": BASE, "grid": {"seed": [0]}})
    before = sorted(p.name for p in tmp_path.iterdir())
    assert main(["--grid", str(grid), "--storage", str(tmp_path / "store"), "--project-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: config key 'name': ") and "'../../x'" in err and err.count("\n") == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    assert not (tmp_path.parent.parent / "x").exists()


def test_the_file_name_stands_in_for_a_missing_name_and_is_checked_too(tmp_path):
    ok = _raw(tmp_path, yaml.safe_dump({"base": BASE, "grid": {"seed": [0]}}), "my_grid.yaml")
    assert load_grid(ok).name == "my_grid"
    bad = _raw(tmp_path, yaml.safe_dump({"base": BASE, "grid": {"seed": [0]}}), "my grid.yaml")
    err = _grid_error(bad)
    assert err.key == "name" and "file name is used" in str(err)


def test_trial_names_are_safe_and_distinct(tmp_path):
    for value in ("a b", "..", "x" * 151):
        err = _grid_error(_write(tmp_path, {"base": BASE, "grid": {"name": ["ok", value]}}))
        assert err.key == "grid.name" and "safe path component" in str(err)
    twins = _grid_error(_write(tmp_path, {"base": BASE, "grid": {"train.lr": [1, 1.0]}}))
    assert twins.key == "grid" and "both named 'lr=1'" in str(twins)
    names = [t.name for t in load_grid(_write(tmp_path, {"base": BASE, "grid": {"data.clients": [[DAIR_CLIENTS[0]]]}})).trials()]
    assert names == [f"clients={DAIR_CLIENTS[0].replace('/', '-')}"]


def test_each_value_is_checked_where_it_comes_from(tmp_path):
    axis = _grid_error(_write(tmp_path, {"base": BASE, "grid": {"train.lr": [0.1, float("nan")]}}))
    assert axis.key == "train.lr" and str(axis).startswith("config key 'train.lr': must be a finite number")
    assert "grid axis 'train.lr'" in str(axis)
    base = _grid_error(_write(tmp_path, {"base": {**BASE, "train": {"lr": float("inf")}}, "grid": {"seed": [0]}}))
    assert base.key == "train.lr" and "in the base of" in str(base)
    _write(tmp_path, {}, {"bad": {"config": {"runtime": {"client_cpus": 0.0001}}}})
    with pytest.raises(ConfigError, match=r"\[0.05, 1024\], got 0.0001 \(in preset .*bad.yaml\)") as exc:
        load_grid(_write(tmp_path, {"preset": "bad", "base": BASE, "grid": {"seed": [0]}}))
    assert exc.value.key == "runtime.client_cpus"


# --------------------------------------------------------------------------- trials that repeat another exactly
FIVE = ["dair_v2x/yizhuang02", "dair_v2x/yizhuang06", "dair_v2x/yizhuang08", "lumpi/client0", "ips300/PC1"]


def _kept_and_dropped(tmp_path: Path, axes: dict, clients=FIVE, **extra):
    grid = load_grid(_write(tmp_path, {"base": {"data": {"clients": clients, "unseen_clients": ["campus/rsu1"]}},
                                       "grid": axes, **extra}))
    return grid, [t.name for t in grid.trials()], {d.name: d.twin for d in grid.dropped}


def test_a_trial_is_dropped_only_when_its_run_would_repeat_another(tmp_path):
    """Participation enters a run only as the clients sampled per round (floor(N * fraction), at least 1): Central's
    one pooled client is sampled at every fraction; FedAvg on 5 clients samples 5, 3 and 2 at 1.0, 0.6 and 0.5
    (all kept), on 4 clients 2 at both 0.6 and 0.5 (a repeat); Local trains only the sampled clients (kept)."""
    grid, kept, dropped = _kept_and_dropped(tmp_path, {"fl.algorithm": ["fedavg", "local", "central"],
                                                       "fl.participation": [1.0, 0.6, 0.5]})
    assert kept == [f"algorithm={a}_participation={p}" for a in ("fedavg", "local") for p in ("1", "0.6", "0.5")] + [
        "algorithm=central_participation=1"]
    assert dropped == {f"algorithm=central_participation={p}": "algorithm=central_participation=1" for p in ("0.6", "0.5")}
    assert [t.index for t in grid.trials()] == list(range(7))  # Tune's indices stay contiguous
    note = grid.dropped_note()
    assert note.startswith("note: dropped 2 trials that repeat another exactly: algorithm=central_participation=0.6 "
                           "runs as algorithm=central_participation=1 (participation 0.6 and 1 both sample 1 of 1 "
                           "client per round)") and "\n" not in note
    _, kept, dropped = _kept_and_dropped(tmp_path, {"fl.participation": [1.0, 0.6, 0.5]}, clients=FIVE[:4])
    assert kept == ["participation=1", "participation=0.6"]
    assert dropped == {"participation=0.5": "participation=0.6"}
    # anything else that differs keeps the trial: another seed, or a twin that the grid excludes
    _, kept, dropped = _kept_and_dropped(tmp_path, {"seed": [0, 1], "fl.participation": [1.0, 0.6]}, clients=FIVE[:1])
    assert kept == ["participation=1_seed=0", "participation=1_seed=1"] and len(dropped) == 2  # (axes sorted by the YAML dump)
    grid, kept, dropped = _kept_and_dropped(tmp_path, {"fl.algorithm": ["central"], "fl.participation": [1.0, 0.6]},
                                            exclude=[{"fl.participation": 1.0}])
    assert kept == ["algorithm=central_participation=0.6"] and not dropped and grid.dropped_note() is None
    for name in GRIDS:  # the shipped grids: only the smoke grid's Central at 0.6
        expected = {"algorithm=central_participation=0.6"} if name == "smoke" else set()
        assert {d.name for d in load_grid(SWEEPS / f"{name}.yaml").dropped} == expected, name


def test_the_dry_run_names_the_dropped_trial(capsys):
    from fedrsu.sweep import main

    assert main(["--grid", str(SWEEPS / "smoke.yaml"), "--dry-run", "--cluster-cpus", "2"]) == 0
    out = capsys.readouterr().out.splitlines()
    notes = [ln for ln in out if ln.startswith("note: dropped")]
    assert len(notes) == 1 and "algorithm=central_participation=0.6 runs as algorithm=central_participation=1" in notes[0]
    assert "5 trials" in out[1] and not any("central_participation=0.6 " in ln for ln in out[2:])


@pytest.mark.slow
def test_a_dropped_trial_would_have_repeated_its_twin_and_a_kept_one_differs(tmp_path):
    """On real in-process runs (two rounds): Central at 0.6 gives exactly Central at 1.0's metrics; Local at 0.6
    does not give Local at 1.0's (only the sampled clients train), so it is kept."""
    from conftest import tiny_config
    from fedrsu.runs.in_process import in_process_experiment

    def history(alg: str, participation: float) -> list[dict]:
        exp = in_process_experiment(tiny_config(fl={"algorithm": alg, "rounds": 2, "participation": participation},
                                                data={"num_points": 64}, train={"max_local_steps": 2, "batch_size": 2},
                                                eval={"max_pairs": 2}))
        try:
            return [{k: v for k, v in m.items() if not k.startswith(("time/", "summary/"))} for m in exp.run()]
        finally:
            exp.close()

    assert history("central", 0.6) == history("central", 1.0)
    full, partial = history("local", 1.0), history("local", 0.6)
    assert full[-1]["seen/epe3d"] != partial[-1]["seen/epe3d"]
