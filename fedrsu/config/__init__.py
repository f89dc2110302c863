"""What a run is asked to do: every config section (data, model, loss, train, fl with its privacy and
straggler settings, runtime, eval), typed loading from YAML and ``key=value`` overrides; imports only
the catalogue and ``fedrsu.common``.

- :mod:`~fedrsu.config.schema`      the sections, :class:`ExperimentConfig`, loading and overrides
- :mod:`~fedrsu.config.privacy`     ``fl.privacy`` (``dp``, ``secagg``)
- :mod:`~fedrsu.config.compression` ``fl.compression`` (``upload``, ``download``, ``error_feedback``)
- :mod:`~fedrsu.config.stragglers`  ``fl.stragglers`` (latency profiles, the straggler policy)

``python -m fedrsu.config`` prints every numeric key with its range.
"""
from fedrsu.common.configtools import ConfigError
from fedrsu.config.schema import (
    MIN_CLIENT_CPUS, SEED_RANGE, DataConfig, EvalConfig, ExperimentConfig, FaultInjection, FLConfig, LossConfig, ModelConfig,
    PopulationConfig, RuntimeConfig, TrainConfig, apply_overrides, config_from_dict, load_config, load_yaml,
    parse_override,
)

__all__ = [
    "MIN_CLIENT_CPUS", "SEED_RANGE", "ConfigError", "DataConfig", "EvalConfig", "ExperimentConfig", "FaultInjection", "FLConfig",
    "LossConfig", "ModelConfig", "PopulationConfig", "RuntimeConfig", "TrainConfig", "apply_overrides",
    "config_from_dict", "load_config", "load_yaml", "parse_override",
]
