"""Simulating a roadside sensor world: the synthetic RSU-SF (paper Sec. IV: the Table 1 sensor
setups and the box-based label generation of Sec. IV-A; the camera's static probability of
Sec. III-B).

Static worlds, tracked traffic, ray-cast LiDAR sweeps and rendered camera frames per client
profile become ``ScenePair`` objects with box ground truth; ``generate`` writes them as shards.
Imports only the shared modules of :mod:`fedrsu.data`, never ``rsusf`` or ``training``.
"""
