# Paper Table 5: the number M of multi-modal (camera) clients whose Chamfer term is weighted by the
# static probability from optical flow, on the DAIR-V2X subset. Central only at M = 0 and M = 7,
# as in the paper.
name: multimodal
description: Multi-modal clients (paper Table 5) - M = 7, 5, 3, 1, 0 on the DAIR-V2X clients
experiment: fedrsu-multimodal
preset: paper
tags: {paper_table: "5"}
base:
  data:
    source: synthetic
    clients: [dair_v2x/yizhuang02, dair_v2x/yizhuang06, dair_v2x/yizhuang08, dair_v2x/yizhuang09,
              dair_v2x/yizhuang10, dair_v2x/yizhuang13, dair_v2x/yizhuang16]
    unseen_clients: []
  model: {backbone: flowstep3d}
  fl: {participation: 1.0}
grid:
  fl.algorithm: [central, local, fedavg, fedprox, scaffold]
  loss.multimodal_clients: [7, 5, 3, 1, 0]
  seed: [0, 1, 2]
exclude:
  - {fl.algorithm: central, loss.multimodal_clients: 5}
  - {fl.algorithm: central, loss.multimodal_clients: 3}
  - {fl.algorithm: central, loss.multimodal_clients: 1}
