"""The scene-flow math, FL-agnostic: neighbour ops, the self-supervised losses (paper Sec. III-B),
metrics (Sec. V-A), the zero-flow baseline, the backbones and the configured model; imports
``fedrsu.config`` and ``fedrsu.common``, never the FL engine, the data, Ray or MLflow.
"""
