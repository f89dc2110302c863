"""Privacy beyond "the points stay home": client-level differential privacy and secure aggregation.

One job per module (pure core: no Ray, no MLflow):

- :mod:`~fedrsu.config.privacy`     ``fl.privacy`` (``dp``, ``secagg``)
- :mod:`~fedrsu.fl.privacy.clipping`   L2 clipping, fixed and adaptive (McMahan et al. 2018; Andrew et al. 2021)
- :mod:`~fedrsu.fl.privacy.accountant` (noise, sampling, rounds) -> (epsilon, delta) with ``dp-accounting``
- :mod:`~fedrsu.fl.privacy.quantize`   fixed point in Z_(2^bits), where masks cancel exactly
- :mod:`~fedrsu.fl.privacy.secagg`     the secure-aggregation protocol (Bonawitz et al., CCS 2017), both roles
- :mod:`~fedrsu.fl.privacy.upload`     the client's private upload and its protocol stages
- :mod:`~fedrsu.fl.privacy.server`     the server's round: stages, unmasking, central noise, the mean

It sits below the loops: :mod:`fedrsu.fl.client` and :mod:`fedrsu.fl.round` call it at their upload and
aggregation steps. Which algorithms qualify is :attr:`fedrsu.fl.algorithm.Algorithm.averages_uploads`.
"""
from __future__ import annotations

from fedrsu.common.configtools import ConfigError
from fedrsu.config.privacy import DPConfig, PrivacyConfig, SecAggConfig

__all__ = ["DPConfig", "PrivacyConfig", "SecAggConfig", "check_algorithm", "check_population"]


def _key(cfg: PrivacyConfig) -> str:
    return "fl.privacy.dp.mode" if cfg.dp.mode != "off" else "fl.privacy.secagg.enabled"


def check_algorithm(cfg: PrivacyConfig, algorithm: str, averages_uploads: bool) -> None:
    """DP and secure aggregation need an aggregate that is a (weighted) mean of the uploaded weights."""
    if cfg.enabled and not averages_uploads:
        raise ConfigError(_key(cfg), f"fl.privacy needs an algorithm whose aggregate is a (weighted) mean of the "
                          f"uploaded weights (fedavg, fedavgm, fedprox, fedadam, ...); fl.algorithm '{algorithm}' "
                          "is not one (it uploads nothing, pools data, or aggregates otherwise)")


def check_population(cfg: PrivacyConfig, population: int, per_round: int) -> None:
    """Secure aggregation needs at least two clients per round (a sum of one is that client's update)."""
    if cfg.secagg.enabled and per_round < 2:
        raise ConfigError("fl.privacy.secagg.enabled", f"needs at least 2 clients per round; {per_round} of "
                          f"{population} are sampled (raise fl.participation or add clients)")
