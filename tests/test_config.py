"""Config loading: unknown keys and bad values fail naming the key."""
import pytest

from fedrsu.fl.algorithms import build_algorithm
from fedrsu.sceneflow.backbones import build_backbone
from fedrsu.config import ConfigError, ExperimentConfig, config_from_dict, load_config, parse_override


def test_defaults_are_the_papers_protocol():
    cfg = ExperimentConfig()
    assert cfg.train.lr == 4e-4 and cfg.loss.beta_ch == 0.75 and cfg.loss.beta_reg == 0.25
    assert len(cfg.data.clients) == 14 and cfg.data.unseen_clients == ("campus/rsu1", "campus/rsu2", "campus/rsu3")


def test_round_trip_through_dict():
    cfg = config_from_dict({"fl": {"rounds": 7, "hparams": {"mu": 0.1}}, "data": {"num_points": 128}})
    assert config_from_dict(cfg.to_dict()) == cfg
    assert cfg.fl.rounds == 7 and cfg.data.num_points == 128


@pytest.mark.parametrize(
    "data, key, fragment",
    [
        ({"fl": {"rondz": 3}}, "fl.rondz", "did you mean 'rounds'"),
        ({"trian": {}}, "trian", "did you mean 'train'"),
        ({"fl": {"rounds": "three"}}, "fl.rounds", "must be an integer in [1, 100000], got 'three'"),
        ({"fl": {"rounds": 0}}, "fl.rounds", "must be an integer in [1, 100000], got 0"),
        ({"fl": {"participation": 1.5}}, "fl.participation", "(0, 1]"),
        ({"train": {"lr": -1}}, "train.lr", "must be a finite number in (0, 10], got -1"),
        ({"train": {"optimizer": "adamw"}}, "train.optimizer", "one of"),
        ({"data": {"clients": ["dair_v2x/nowhere"]}}, "data.clients", "unknown client"),
        ({"data": {"clients": "dair_v2x/yizhuang02"}}, "data.clients", "expected a list"),
        ({"data": {"unseen_clients": ["dair_v2x/yizhuang02"]}}, "data.unseen_clients", "also training clients"),
        ({"data": {"source": "shards"}}, "data.shard_dir", "required"),
        ({"data": {"vehicle_clients": 9}}, "data.vehicle_clients", "[0, 4]"),
        ({"model": {"options": []}}, "model.options", "mapping"),
    ],
)
def test_bad_config_names_the_key(data, key, fragment):
    with pytest.raises(ConfigError) as err:
        config_from_dict(data)
    assert err.value.key == key
    assert key in str(err.value) and fragment in str(err.value)


def test_yaml_errors_name_the_file(tmp_path):
    path = tmp_path / "exp.yaml"
    path.write_text("fl:\n  rounds: 2\n  algorithm_: fedavg\n")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert "fl.algorithm_" in str(err.value) and str(path) in str(err.value)
    path.write_text("fl: [unclosed\n")
    with pytest.raises(ConfigError, match="invalid YAML"):
        load_config(path)
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.yaml")


def test_overrides_are_typed_and_validated(tmp_path):
    path = tmp_path / "exp.yaml"
    path.write_text("fl: {rounds: 2}\n")
    cfg = load_config(path, ["fl.rounds=5", "fl.participation=0.5", "model.preset=paper"])
    assert (cfg.fl.rounds, cfg.fl.participation, cfg.model.preset) == (5, 0.5, "paper")
    assert parse_override("data.clients=[ips300/PC1]") == ("data.clients", ["ips300/PC1"])
    with pytest.raises(ConfigError, match="key=value"):
        parse_override("fl.rounds")
    with pytest.raises(ConfigError) as err:
        load_config(path, ["fl.rounds=-2"])
    assert err.value.key == "fl.rounds"


def test_unknown_algorithm_backbone_and_hparam_are_named():
    with pytest.raises(ConfigError) as err:
        build_algorithm("fedavgg")
    assert err.value.key == "fl.algorithm" and "fedavg" in str(err.value)
    with pytest.raises(ConfigError) as err:
        build_algorithm("fedavg", {"mu": 0.1})
    assert err.value.key == "fl.hparams.mu"
    with pytest.raises(ConfigError) as err:
        build_backbone("flownet4d")
    assert err.value.key == "model.backbone"
    with pytest.raises(ConfigError) as err:
        build_backbone("flownet3d", "huge")
    assert err.value.key == "model.preset"
