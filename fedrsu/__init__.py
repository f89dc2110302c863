"""fedrsu: federated, self-supervised LiDAR scene flow on roadside units (the FedRSU system).

The pure core: no Ray, no MLflow (those live in ``actors/`` and ``dashboards/``); the layer
order of its modules is in docs/ARCHITECTURE.md and enforced by the import-linter contracts
in pyproject.toml. Importing this package loads nothing else.
"""
__version__ = "0.1.0"
