# Paper Table 2 (multi-modal generalized FL): Central, Local, Local + M.M., FedAvg, FedAvg + M.M.
# x full and partial (50 %) participation; M = 7: the seven DAIR-V2X clients (the training clients
# with cameras) weight their Chamfer term by the static probability from optical flow. Same clients
# and MLflow experiment as paper_gfl, so `python -m dashboards.report --experiment fedrsu-paper_gfl
# --sweep all` shows both grids in one generalization table.
name: paper_mm_gfl
description: Multi-modal generalization (paper Table 2) - Central, Local(+M.M.), FedAvg(+M.M.) x full/partial
experiment: fedrsu-paper_gfl
preset: paper
tags: {paper_table: "2"}
base:
  data:
    source: synthetic
    clients: [dair_v2x/yizhuang02, dair_v2x/yizhuang06, dair_v2x/yizhuang08, dair_v2x/yizhuang09,
              dair_v2x/yizhuang10, dair_v2x/yizhuang13, dair_v2x/yizhuang16, lumpi/client0, lumpi/client1,
              lumpi/client2, lumpi/client3, lumpi/client4, ips300/PC1, ips300/PC2]
    unseen_clients: [campus/rsu1, campus/rsu2, campus/rsu3]
  model: {backbone: flowstep3d}
grid:
  fl.algorithm: [central, local, fedavg]
  loss.multimodal_clients: [0, 7]
  fl.participation: [1.0, 0.5]
  seed: [0, 1, 2]
exclude:
  - {fl.algorithm: central, loss.multimodal_clients: 7}
  - {fl.algorithm: central, fl.participation: 0.5}
  - {fl.algorithm: local, fl.participation: 0.5}
