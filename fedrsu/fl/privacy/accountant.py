"""The privacy accountant: (noise multiplier, sampling, rounds) -> (epsilon, delta), by Google's
``dp-accounting`` library (its RDP accountant: Mironov, "Renyi Differential Privacy", CSF 2017).

Central DP. A round samples ``k`` of the ``N`` training clients uniformly *without* replacement
(fixed size, :func:`fedrsu.fl.participation.sample_clients`), so a round is a
``SampledWithoutReplacementDpEvent(N, m, Gaussian)`` with ``m`` the number sampled (k, or
ceil(k * overselect) under over-selection), analysed by Wang, Balle and Kasiviswanathan,
"Subsampled Renyi Differential Privacy and Analytical Moments Accountant", AISTATS 2019. That
analysis is for the *replace-one* neighbouring relation (N is public), under which a sum of updates
clipped to norm C moves by up to 2C: the Gaussian's noise multiplier relative to that sensitivity
is z / 2 (the library's multiplier is "noise std / L2 sensitivity"). Adaptive clipping adds a
second Gaussian on the count of unclipped updates (sensitivity 1, std sigma_b), composed in the
same event. Local DP: each release of a client is a Gaussian with multiplier z / 2, composed over
every round (the server knows who took part, so sampling does not amplify it).
See docs/ARCHITECTURE.md, "Privacy", for why this matches what a run does.
"""
from __future__ import annotations

import math

import dp_accounting as dpa
import numpy as np
from dp_accounting import mechanism_calibration
from dp_accounting.rdp import rdp_privacy_accountant as rdp

REPLACE_ONE = dpa.NeighboringRelation.REPLACE_ONE
# RDP orders: epsilon is a valid bound at any set of orders (the best one is taken), a grid only decides how
# tight. This one is coarser than the library's 156 orders (the same epsilon on the settings of our tests and
# benches, to 3 digits) because the sampled-without-replacement bound costs O(order^2) per order.
ORDERS = (1.25, 1.5, 1.75, 2.0, 2.5, 3.0, 3.5, 4.0, 5.0, 6.0, 8.0, 10.0, 12.0, 14.0, 16.0, 20.0, 24.0, 28.0, 32.0,
          48.0, 64.0, 128.0, 256.0, 512.0, 1024.0)
_CURVES: dict[str, np.ndarray] = {}


def round_event(noise_multiplier: float, population: int, sampled: int, count_noise_std: float | None = None,
                local: bool = False, groups: int = 1) -> dpa.DpEvent:
    """One round's DP event under replace-one adjacency (the update sum's sensitivity is 2C); ``groups``
    separately clipped parts of the update (parameters, buffers) are one Gaussian each."""
    parts = [dpa.GaussianDpEvent(noise_multiplier / 2.0) for _ in range(groups)]
    if count_noise_std is not None:
        parts.append(dpa.GaussianDpEvent(count_noise_std))
    gauss: dpa.DpEvent = parts[0] if len(parts) == 1 else dpa.ComposedDpEvent(parts)
    if local or sampled >= population:
        return gauss
    return dpa.SampledWithoutReplacementDpEvent(population, sampled, gauss)


def _rdp_curve(event: dpa.DpEvent) -> np.ndarray:
    """One round's RDP curve (cached by the event's value); rounds compose by multiplying it (RDP adds up)."""
    key = repr(event)
    if key not in _CURVES:
        relation = REPLACE_ONE if _replace_one(event) else dpa.NeighboringRelation.ADD_OR_REMOVE_ONE
        acc = rdp.RdpAccountant(list(ORDERS), relation)
        acc.compose(event)
        _CURVES[key] = np.array(acc._rdp)  # noqa: SLF001 - the library keeps the curve private
    return _CURVES[key]


def _replace_one(event: dpa.DpEvent) -> bool:
    return not isinstance(event, dpa.PoissonSampledDpEvent)


def epsilon_of(event: dpa.DpEvent, rounds: int, delta: float) -> float:
    """Epsilon at ``delta`` of ``rounds`` compositions of ``event`` (the library's RDP-to-DP conversion)."""
    if rounds <= 0:
        return 0.0
    eps, _ = rdp.compute_epsilon(np.array(ORDERS), _rdp_curve(event) * rounds, delta)
    return float(eps)


def epsilon(noise_multiplier: float, population: int, sampled: int, rounds: int, delta: float,
            count_noise_std: float | None = None, local: bool = False, groups: int = 1) -> float:
    """Epsilon after ``rounds`` rounds at ``delta`` (inf without noise, 0 after no round)."""
    if rounds <= 0:
        return 0.0
    if noise_multiplier <= 0:
        return math.inf
    return epsilon_of(round_event(float(noise_multiplier), int(population), int(sampled), count_noise_std, bool(local),
                                  groups), rounds, delta)


def accountant_for(noise_multiplier: float, population: int, sampled: int, rounds: int,
                   count_noise_std: float | None = None, local: bool = False, groups: int = 1) -> rdp.RdpAccountant:
    """The library's accountant with ``rounds`` rounds composed (for callers that want its API)."""
    acc = rdp.RdpAccountant(list(ORDERS), REPLACE_ONE)
    acc.compose(round_event(noise_multiplier, population, sampled, count_noise_std, local, groups), rounds)
    return acc


def calibrate_noise(target_epsilon: float, delta: float, population: int, sampled: int, rounds: int,
                    count_noise_std: float | None = None, local: bool = False, groups: int = 1) -> float:
    """The smallest noise multiplier whose epsilon after ``rounds`` rounds is at most the target
    (``dp_accounting.mechanism_calibration``, bisection on the accountant above)."""
    def make_event(z: float) -> dpa.DpEvent:
        return dpa.SelfComposedDpEvent(round_event(z, population, sampled, count_noise_std, local, groups), rounds)

    return float(mechanism_calibration.calibrate_dp_mechanism(
        lambda: rdp.RdpAccountant(list(ORDERS), REPLACE_ONE), make_event, target_epsilon, delta,
        mechanism_calibration.LowerEndpointAndGuess(1e-3, 1.0), tol=1e-3))
