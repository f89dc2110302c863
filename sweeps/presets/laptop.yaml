description: >
  A 2-core laptop: tiny models, 256 points per cloud, the smallest synthetic RSU-SF (6 training
  and 3 test pairs per client), 8 rounds of 1 local epoch at batch 2. Same optimiser and learning
  rate as the paper. A trial's cost is mostly starting its 17+ actors, so the rounds are cheap:
  paper_gfl (14 trials at one seed) runs in well under an hour on 2 cores.
config:
  data: {synthetic_size: smoke, num_points: 256}
  model: {preset: tiny}
  train: {optimizer: adam, lr: 4.0e-4, batch_size: 2, local_epochs: 1}
  fl: {rounds: 8, eval_every: 1}
  eval: {batch_size: 4}
