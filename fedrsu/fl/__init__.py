"""The FL engine, task-agnostic: the algorithm contract and registry (``algorithm``, ``algorithms/``),
the one round loop and the one local loop, executors, participation, the simulated clock, server
optimisers, ``privacy/``, the generic client, evaluation protocol and the experiment; imports
``fedrsu.config``, ``fedrsu.catalog`` and ``fedrsu.common``, never scene flow, data, Ray or MLflow.
"""
