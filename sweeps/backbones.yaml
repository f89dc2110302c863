# Paper Table 7: the three self-supervised scene-flow backbones under multi-modal FedAvg
# (M = 7 camera clients) on the DAIR-V2X clients; the table reports the per-client means.
name: backbones
description: Backbones (paper Table 7) - FlowStep3D, PointPWC-Net, FlowNet3D with multi-modal FedAvg
experiment: fedrsu-backbones
preset: paper
tags: {paper_table: "7"}
base:
  data:
    source: synthetic
    clients: [dair_v2x/yizhuang02, dair_v2x/yizhuang06, dair_v2x/yizhuang08, dair_v2x/yizhuang09,
              dair_v2x/yizhuang10, dair_v2x/yizhuang13, dair_v2x/yizhuang16]
    unseen_clients: []
  loss: {multimodal_clients: 7}
  fl: {algorithm: fedavg, participation: 1.0}
grid:
  model.backbone: [flowstep3d, pointpwc, flownet3d]
  seed: [0, 1, 2]
