"""The FL engine, task-agnostic: the algorithm contract and registry (``algorithm``, ``algorithms/``),
the one round loop and the one local loop, the asynchronous loop, executors, participation, the simulated
clock and its traces, server optimisers, the round protocol and ``privacy/``, the generic client, the
evaluation protocol and the experiment; imports ``fedrsu.config``, ``fedrsu.catalog`` and ``fedrsu.common``,
never scene flow, data, Ray or MLflow.
"""
