description: >
  A 2-core laptop: tiny models, 256 points per cloud, the smallest synthetic RSU-SF (6 training
  and 3 test pairs per client), 4 rounds. Same optimiser and learning rate as the paper, batch 4.
  paper_gfl (14 trials, 17 clients each) finishes well under an hour on 2 cores.
config:
  data: {synthetic_size: smoke, num_points: 256}
  model: {preset: tiny}
  train: {optimizer: adam, lr: 4.0e-4, batch_size: 4, local_epochs: 1}
  fl: {rounds: 4, eval_every: 1}
  eval: {batch_size: 4}
