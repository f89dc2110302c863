"""RSU-SF data: the 21-client catalogue, Parquet shards, the released-layout converter and the
synthetic RSU-SF (Table 1 sensor profiles, ray-cast LiDAR, camera optical flow, box ground truth).

Entry point: ``python -m fedrsu.data {convert,synth,stats}``.
"""
