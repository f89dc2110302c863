"""Serving a client's pairs at training time (paper Sec. III-C: each RSU trains on the data it
holds; Sec. V-A: local epochs of mini-batches): reading its shards or generating its synthetic
shard on first use, sampling and batching points, and the data-property statistics of Sec. IV-B
(``fig:data``).

May import ``sim`` (for the synthetic shards) and the shared modules, never ``rsusf``.
"""
