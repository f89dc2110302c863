# Paper Table 6 (personalized FL) on the 7 DAIR-V2X clients: Central, Local and the ten
# personalized settings; each client's own model on its own test split (mean, std over clients,
# improved ratio against the Local run of the same seed). FlowStep3D, single-modal loss.
name: paper_pfl
description: Personalization (paper Table 6) - Central, Local and 9 FL settings on the DAIR-V2X clients
experiment: fedrsu-paper_pfl
preset: paper
tags: {paper_table: "6"}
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
  fl.algorithm: [central, local, fedavg, fedavg_ft, fedprox, fedprox_ft, ditto, fedper, fedrep, pfedme, pfedgraph]
  seed: [0, 1, 2]
