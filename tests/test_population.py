"""Populations of virtual RSUs: stable ids, the profile mix, the plan and its evaluation subset, config errors."""
from collections import Counter
from pathlib import Path

import pytest

from fedrsu.fl.algorithms import build_algorithm
from fedrsu.catalog import check_client_ids, client_info
from fedrsu.catalog import population as P
from fedrsu.config import ConfigError, config_from_dict
from fedrsu.data.preflight import check_client_data, needs_from_specs
from fedrsu.runs.grid import load_grid
from fedrsu.fl.plan import CENTRAL_ID, plan_clients

REPO = Path(__file__).resolve().parents[1]


def population_config(**population):
    return config_from_dict({"data": {"population": population}})


def profiles(cfg):
    pop = cfg.data.population
    return {c: P.profile_of(pop, c) for c in P.seen_ids(pop) + P.unseen_ids(pop)}


def test_ids_and_profiles_are_stable_as_the_population_grows():
    small, big = population_config(count=200, unseen=2), population_config(count=400, unseen=5)
    assert P.seen_ids(small.data.population)[:3] == ("pop/00000", "pop/00001", "pop/00002")
    assert P.unseen_ids(small.data.population) == ("pop/u0000", "pop/u0001")
    a, b = profiles(small), profiles(big)
    assert all(b[c] == p for c, p in a.items())  # every existing id keeps its profile
    assert a == profiles(population_config(count=200, unseen=2))  # same config, same population
    other = profiles(population_config(count=200, unseen=2, seed=1))
    assert sum(other[c] != p for c, p in a.items()) > 100  # the population seed redraws the profiles
    assert {p for c, p in a.items() if c.startswith("pop/u")} <= {"campus/rsu1", "campus/rsu2", "campus/rsu3"}


def test_profiles_follow_the_configured_mix():
    cfg = population_config(count=4000, unseen=0, profiles={"dair_v2x/yizhuang02": 3, "lumpi/client0": 1, "ips300/PC1": 0})
    counts = Counter(profiles(cfg).values())
    assert set(counts) == {"dair_v2x/yizhuang02", "lumpi/client0"}  # a weight of 0 never appears
    assert counts["dair_v2x/yizhuang02"] / 4000 == pytest.approx(0.75, abs=0.03)
    default = Counter(p.split("/")[0] for p in profiles(population_config(count=2800, unseen=0)).values())
    assert default["dair_v2x"] / 2800 == pytest.approx(7 / 14, abs=0.04)  # the RSU-SF seen mix: 7 DAIR, 5 LUMPI, 2 IPS
    assert default["lumpi"] / 2800 == pytest.approx(5 / 14, abs=0.04)


def test_a_population_id_resolves_to_its_profiles_properties():
    pop = population_config(count=50).data.population
    for cid in P.seen_ids(pop) + P.unseen_ids(pop):
        info, profile = client_info(cid, pop), client_info(P.profile_of(pop, cid))
        assert info.client_id == cid and info.profile == profile.client_id
        assert (info.has_gt, info.camera, info.vehicle, info.scenario) == (profile.has_gt, profile.camera,
                                                                           profile.vehicle, profile.scenario)
    with pytest.raises(KeyError, match="data.population"):
        client_info("pop/00001")  # a population id needs its population
    with pytest.raises(KeyError, match="not a client of this population"):
        client_info("pop/00050", pop)
    check_client_ids(["pop/00042", "pop/u0003", "lumpi/client0"], "runtime.inject.crash")
    for bad in ("pop/42", "pop/u3", "pop/000042"):
        with pytest.raises(ConfigError, match="runtime.inject.crash"):
            check_client_ids([bad], "runtime.inject.crash")


def test_the_plan_trains_every_rsu_and_evaluates_a_fixed_seeded_subset():
    cfg = population_config(count=300, unseen=2, eval_clients=7)
    pop = cfg.data.population
    plan = plan_clients(cfg, build_algorithm("fedavg", {}))
    assert plan.population == P.seen_ids(pop) and plan.unseen == P.unseen_ids(pop)
    assert len(plan.seen) == 7 and set(plan.seen) <= set(plan.population)
    assert all(client_info(c, pop).has_gt for c in plan.seen)
    assert plan.seen == plan_clients(cfg, build_algorithm("local", {})).seen  # fixed: the same for every algorithm
    assert plan.seen != plan_clients(population_config(count=300, unseen=2, eval_clients=7, seed=3),
                                     build_algorithm("fedavg", {})).seen
    evaluated = {s.client_id for s in plan.specs if s.eval_source}
    assert evaluated == set(plan.seen) | set(plan.unseen)  # no other client ever reads a test split
    assert plan.spec("pop/u0001").train_sources == () and plan.unseen_models == plan.seen
    everyone = plan_clients(population_config(count=300, unseen=2, eval_clients=None), build_algorithm("fedavg", {}))
    assert len(everyone.seen) == sum(client_info(c, pop).has_gt for c in plan.population)


def test_central_pools_the_population_and_multimodal_takes_the_first_camera_rsus():
    cfg = config_from_dict({"data": {"population": {"count": 40, "eval_clients": 3}}, "fl": {"algorithm": "central"},
                            "loss": {"multimodal_clients": 2}})
    plan = plan_clients(cfg, build_algorithm("central", {}))
    pooled = plan.spec(CENTRAL_ID)
    assert plan.population == (CENTRAL_ID,) and pooled.train_sources == P.seen_ids(cfg.data.population)
    cams = [c for c in pooled.train_sources if client_info(c, cfg.data.population).camera][:2]
    assert pooled.multimodal_sources == tuple(cams) and len(plan.seen) == 3


@pytest.mark.parametrize("data, key", [
    ({"population": {"count": 0}}, "data.population.count"),
    ({"population": {"count": P.MAX_COUNT + 1}}, "data.population.count"),
    ({"population": {"unseen": -1}}, "data.population.unseen"),
    ({"population": {"profiles": {"dair_v2x/nowhere": 1}}}, "data.population.profiles"),
    ({"population": {"profiles": {"lumpi/client0": 0}}}, "data.population.profiles"),
    ({"population": {"profiles": {"lumpi/client0": -1}}}, "data.population.profiles.lumpi/client0"),
    ({"population": {"unseen_profiles": {"lumpi/client1": 1}}}, "data.population.unseen_profiles"),
    ({"population": {"eval_clients": 0}}, "data.population.eval_clients"),
    ({"population": {"train_pairs": 0}}, "data.population.train_pairs"),
    ({"population": {"colour": "red"}}, "data.population.colour"),
    ({"population": {}, "clients": ["lumpi/client0"]}, "data.clients"),
    ({"population": {}, "unseen_clients": []}, "data.unseen_clients"),
    ({"population": {}, "vehicle_clients": 1}, "data.vehicle_clients"),
    ({"population": {}, "source": "shards", "shard_dir": "/tmp"}, "data.population"),
    ({"clients": ["pop/00001"]}, "data.clients"),
])
def test_config_errors_name_the_key(data, key):
    with pytest.raises(ConfigError) as err:
        config_from_dict({"data": data})
    assert err.value.key == key


def test_preflight_has_nothing_to_check_for_a_synthetic_population():
    cfg = population_config(count=10000)
    plan = plan_clients(cfg, build_algorithm("fedavg", {}))
    assert check_client_data(cfg.data, needs_from_specs(plan.specs)) == []


def test_an_override_turns_a_catalogue_config_into_a_population_and_paper_grids_keep_the_catalogue():
    cfg = config_from_dict({}).with_overrides({"data.population.count": 50})
    assert cfg.data.population.count == 50 and cfg.data.population.unseen == 3
    assert config_from_dict(cfg.to_dict()) == cfg  # round trip (MLflow params, checkpoints)
    for path in sorted((REPO / "sweeps").glob("paper_*.yaml")):
        assert all(t.config.data.population is None for t in load_grid(path).trials()), path.name


def test_a_population_is_one_mlflow_dataset_named_by_its_recipe():
    from actors.tracking import shard_datasets

    a = shard_datasets(population_config(count=10_000).data)
    b = shard_datasets(population_config(count=10_000).data)
    c = shard_datasets(population_config(count=9_999).data)
    assert len(a) == 1 and a[0][0].name == "population/all" and a[0][1] == "train"
    assert a[0][0].digest == b[0][0].digest != c[0][0].digest  # the recipe names the data
    assert '"count": 10000' in a[0][0].profile
