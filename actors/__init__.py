"""The Ray layer: RSU client actors, the server actor, the Ray executor, the Tune trial,
MLflow tracking and the sweep driver. Thin wrappers over the pure core in ``fedrsu``."""
