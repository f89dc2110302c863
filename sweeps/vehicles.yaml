# Paper Table 8: V = 0..4 DAIR-V2X vehicle clients join the 7 DAIR-V2X RSU clients in FedAvg
# training (vehicles have no ground truth: evaluation stays on the RSU clients). Central only at
# V = 0 and V = 4, as in the paper.
name: vehicles
description: Vehicle clients (paper Table 8) - V = 0..4 with FedAvg on the DAIR-V2X clients
experiment: fedrsu-vehicles
preset: paper
tags: {paper_table: "8"}
base:
  data:
    source: synthetic
    clients: [dair_v2x/yizhuang02, dair_v2x/yizhuang06, dair_v2x/yizhuang08, dair_v2x/yizhuang09,
              dair_v2x/yizhuang10, dair_v2x/yizhuang13, dair_v2x/yizhuang16]
    unseen_clients: []
  model: {backbone: flowstep3d}
  loss: {multimodal_clients: 0}
  fl: {participation: 1.0}
grid:
  fl.algorithm: [central, fedavg]
  data.vehicle_clients: [0, 1, 2, 3, 4]
  seed: [0, 1, 2]
exclude:
  - {fl.algorithm: central, data.vehicle_clients: 1}
  - {fl.algorithm: central, data.vehicle_clients: 2}
  - {fl.algorithm: central, data.vehicle_clients: 3}
