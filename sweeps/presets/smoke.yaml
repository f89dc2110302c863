description: >
  A few minutes on a 2-core laptop (the README's first command): tiny models, 512 points per
  cloud, the smallest synthetic RSU-SF, 3 rounds, batch 2.
config:
  data: {synthetic_size: smoke, num_points: 512}
  model: {preset: tiny}
  train: {batch_size: 2, local_epochs: 1}
  fl: {rounds: 3}
