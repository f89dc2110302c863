"""RSU-SF data; imports ``config``, ``catalog`` and ``common``, never the FL engine or scene flow.

Split by job: ``sim/`` simulates a roadside sensor world (the synthetic RSU-SF:
Table 1 sensor profiles, ray-cast LiDAR, rendered camera frames, box ground truth), ``rsusf/``
converts the released RSU-SF tree into shards, and ``training/`` serves a client's pairs at
training time (reading its shards or generating its synthetic shard on first use, sampling and
batching points, dataset statistics). The three share ``pairs`` (``ScenePair``, the in-memory
pair all of them speak), ``shards`` (the Parquet shard format both producers write and training
reads), ``mapped`` (the same shards as memory-mapped Arrow IPC files, read pair by pair: a population's
virtual RSUs), ``optical_flow`` (optical flow -> the paper's static probability) and ``progress``
(console progress of the long synth and convert jobs).

Entry point: ``python -m fedrsu.data {convert,synth,stats}``.
"""
