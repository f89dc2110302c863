"""The RSU client: where the generic FL client meets scene flow and the data; imports ``fl``, ``sceneflow``,
``data`` and the floors below them.

An RSU (paper Sec. III-A) holds its own shard(s) and test split, trains a scene-flow
backbone with the self-supervised loss (:mod:`fedrsu.rsu.task`, paper Sec. III-B) through
the generic client's phases, and is scored on its test split (:mod:`fedrsu.rsu.client`).
"""
