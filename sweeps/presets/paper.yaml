description: >
  The paper's training settings (FedRSU Sec. V-A): 50 rounds, 1 local epoch, batch 32, Adam with
  learning rate 4e-4, published model sizes, 4096 points per cloud (the reference implementation's
  sampling; test clouds drawn 80 % from tracked boxes, as its test sampler does) and the RSU-SF
  sample counts of Table 1 for synthetic data. For the released RSU-SF,
  add --set data.source=shards --set data.shard_dir=/path/to/shards.
config:
  data: {synthetic_size: paper, num_points: 4096}
  model: {preset: paper}
  train: {optimizer: adam, lr: 4.0e-4, batch_size: 32, local_epochs: 1}
  fl: {rounds: 50, eval_every: 1}
  eval: {batch_size: 4, tracked_share: 0.8}
  # a PointPWC-Net paper round checkpoint is ~100 MB of weights; every 5 rounds keeps resume cheap
  runtime: {checkpoint_every: 5}
