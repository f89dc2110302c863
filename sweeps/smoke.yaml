# Smoke sweep: FedAvg, Local and Central x full and partial participation on a small
# synthetic RSU-SF (5 training clients, 1 unseen Campus client), tiny FlowNet3D.
# Runs in a few minutes on a 2-core laptop: python -m fedrsu.sweep --grid sweeps/smoke.yaml
name: smoke
experiment: fedrsu-smoke
base:
  data:
    source: synthetic
    synthetic_size: smoke
    clients: [dair_v2x/yizhuang02, dair_v2x/yizhuang06, dair_v2x/yizhuang08, lumpi/client0, ips300/PC1]
    unseen_clients: [campus/rsu1]
    num_points: 512
  model: {backbone: flownet3d, preset: tiny}
  train: {batch_size: 2, local_epochs: 1}
  fl: {rounds: 3}
grid:
  fl.algorithm: [fedavg, local, central]
  fl.participation: [1.0, 0.6]
