# Smoke sweep: FedAvg, Local and Central x full and partial participation on a small
# synthetic RSU-SF (5 training clients, 1 unseen Campus client), tiny FlowNet3D.
# Runs in a few minutes on a 2-core laptop: python -m fedrsu.sweep --grid sweeps/smoke.yaml
name: smoke
experiment: fedrsu-smoke
preset: smoke
base:
  data:
    source: synthetic
    clients: [dair_v2x/yizhuang02, dair_v2x/yizhuang06, dair_v2x/yizhuang08, lumpi/client0, ips300/PC1]
    unseen_clients: [campus/rsu1]
  model: {backbone: flownet3d}
  # one client actor per core, each hosting its share of the 6 clients (same results as one actor per
  # client, far less start-up per trial: README "Several clients per actor")
  runtime: {clients_per_actor: auto}
grid:
  fl.algorithm: [fedavg, local, central]
  fl.participation: [1.0, 0.6]
