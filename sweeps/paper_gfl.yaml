# Paper Table 3 (generalized FL): Local, Central and six FL algorithms x full and partial (50 %)
# participation on the 14 seen RSU clients, evaluated on the seen clients' test data and on the
# three held-out Campus clients (unseen). FlowStep3D, single-modal loss (s_a discarded).
# Central and Local ignore participation: their partial cells repeat the full value, as in the paper.
#   python -m fedrsu.sweep --grid sweeps/paper_gfl.yaml                    # paper scale (cluster)
#   python -m fedrsu.sweep --grid sweeps/paper_gfl.yaml --preset laptop --set seed=0
name: paper_gfl
description: Generalization (paper Table 3) - 8 methods x full/partial participation, seen and unseen clients
experiment: fedrsu-paper_gfl
preset: paper
tags: {paper_table: "3"}
base:
  data:
    source: synthetic
    clients: [dair_v2x/yizhuang02, dair_v2x/yizhuang06, dair_v2x/yizhuang08, dair_v2x/yizhuang09,
              dair_v2x/yizhuang10, dair_v2x/yizhuang13, dair_v2x/yizhuang16, lumpi/client0, lumpi/client1,
              lumpi/client2, lumpi/client3, lumpi/client4, ips300/PC1, ips300/PC2]
    unseen_clients: [campus/rsu1, campus/rsu2, campus/rsu3]
  model: {backbone: flowstep3d}
  loss: {multimodal_clients: 0}
grid:
  fl.algorithm: [central, local, fedavg, fedavgm, fedprox, scaffold, fednova, fedadam]
  fl.participation: [1.0, 0.5]
  seed: [0, 1, 2]
exclude:
  - {fl.algorithm: central, fl.participation: 0.5}
  - {fl.algorithm: local, fl.participation: 0.5}
