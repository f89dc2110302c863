# Populations of virtual RSUs (issue 19): FedAvg and FedProx on 200 and 1,000 synthetic RSUs drawn from the
# RSU-SF sensor profiles, 10 % sampled per round, 20 seen RSUs + 3 unseen Campus-like RSUs evaluated.
# Each RSU's shard is generated where it first trains (about 0.2-0.4 s per RSU at the smoke size) and read
# through a memory map, so the unsampled RSUs cost nothing but their ids.
#   python -m fedrsu.sweep --grid sweeps/population.yaml --dry-run
name: population
experiment: fedrsu-population
preset: smoke
base:
  data:
    source: synthetic
    population: {unseen: 3, train_pairs: 2, test_pairs: 1, eval_clients: 20}
  model: {backbone: flownet3d}
  fl: {participation: 0.1}
  runtime: {clients_per_actor: auto}  # a few actors host all the RSUs (one actor per RSU would be 1,000 processes)
grid:
  data.population.count: [200, 1000]
  fl.algorithm: [fedavg, fedprox]
