# Paper Table 3 (generalized FL), each method at its best setting: every method's own keys searched on the seen
# clients' validation split (data.val_share of their training pairs; the test pairs are never searched on), 8
# samples per method under ASHA, then each method's best values rerun with three seeds and every round. The
# report's tables read those reruns and name the chosen values next to each method.
#   python -m fedrsu.sweep --grid sweeps/tune_paper_gfl.yaml --dry-run
#   python -m fedrsu.sweep --grid sweeps/tune_paper_gfl.yaml --preset laptop
name: tune_paper_gfl
description: Table 3 methods, each tuned (client lr, FedProx mu, server lr and momentum) under ASHA, then 3 seeds
experiment: fedrsu-tune_paper_gfl
preset: paper
tags: {paper_table: "3"}
base:
  data:
    source: synthetic
    clients: [dair_v2x/yizhuang02, dair_v2x/yizhuang06, dair_v2x/yizhuang08, dair_v2x/yizhuang09,
              dair_v2x/yizhuang10, dair_v2x/yizhuang13, dair_v2x/yizhuang16, lumpi/client0, lumpi/client1,
              lumpi/client2, lumpi/client3, lumpi/client4, ips300/PC1, ips300/PC2]
    unseen_clients: [campus/rsu1, campus/rsu2, campus/rsu3]
    val_share: 0.2
  model: {backbone: flowstep3d}
  loss: {multimodal_clients: 0}
grid:
  fl.algorithm: [central, local, fedavg, fedavgm, fedprox, scaffold, fednova, fedadam]
search:
  metric: val/seen/loss  # the self-supervised loss on held-out training pairs (they have no ground-truth flow)
  mode: min
  num_samples: 8
  searcher: tpe
  seed: 0
  scheduler: {type: asha, grace_period: 2, reduction_factor: 3}
  space:
    train.lr: {loguniform: [1.0e-4, 3.0e-3]}
    train.local_epochs: {choice: [1, 2]}
    fl.hparams.mu: {loguniform: [1.0e-3, 1.0], when: {fl.algorithm: fedprox}}
    fl.hparams.server_lr: {loguniform: [1.0e-2, 1.0], when: {fl.algorithm: fedadam}}
    fl.hparams.momentum: {uniform: [0.5, 0.95], when: {fl.algorithm: fedavgm}}
then: {seeds: [0, 1, 2]}
