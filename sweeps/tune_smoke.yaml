# A hyperparameter search small enough for CI: FedAvg and FedProx, each searching its client learning rate (and
# FedProx its mu) on the seen clients' validation split (data.val_share: never the test pairs), 3 samples under
# ASHA, then each method's best values rerun with two seeds and every round.
#   python -m fedrsu.sweep --grid sweeps/tune_smoke.yaml --dry-run
#   python -m fedrsu.sweep --grid sweeps/tune_smoke.yaml
name: tune_smoke
experiment: fedrsu-tune-smoke
preset: smoke
base:
  data:
    source: synthetic
    clients: [dair_v2x/yizhuang02, dair_v2x/yizhuang06, ips300/PC1]
    unseen_clients: [campus/rsu1]
    val_share: 0.3
  model: {backbone: flownet3d}
  runtime: {clients_per_actor: auto}
grid:
  fl.algorithm: [fedavg, fedprox]
search:
  metric: val/seen/loss  # the self-supervised loss on held-out training pairs (they have no ground-truth flow)
  mode: min
  num_samples: 3
  searcher: random
  seed: 0
  scheduler: {type: asha, grace_period: 1, reduction_factor: 3}
  space:
    train.lr: {loguniform: [1.0e-4, 1.0e-2]}
    fl.hparams.mu: {loguniform: [1.0e-3, 1.0e-1], when: {fl.algorithm: fedprox}}
then: {seeds: [0, 1]}
