# Compressed updates (fl.compression, issue 32): FedAvg with float32 uploads against bf16, int8 (stochastic
# rounding), top-k 10 % of each tensor with int8 values and error feedback, and QSGD with 16 levels, on a mix of
# urban RSUs (fibre) and rural RSUs on a slow cellular uplink, with a round deadline. The encoded size is what
# the simulated clock charges: a rural RSU's float32 upload of the tiny FlowNet3D (0.33 MB) takes 5.3 s at
# 0.5 Mbit/s and makes it miss the 10 s deadline, a compressed one arrives in time. Compare the runs on
# comm/bytes_up (the report's epe3d against uploaded megabytes), participation/arrived and time/sim_clock_s.
#   python -m fedrsu.sweep --grid sweeps/compression.yaml --preset laptop --set seed=0
name: compression
description: FedAvg with none / bf16 / int8 / topk 10 % + int8 with error feedback / QSGD-16 uploads, urban/rural RSUs, 10 s deadline
experiment: fedrsu-compression
preset: laptop
base:
  data:
    source: synthetic
    clients: [dair_v2x/yizhuang02, dair_v2x/yizhuang06, dair_v2x/yizhuang08, dair_v2x/yizhuang09,
              dair_v2x/yizhuang10, dair_v2x/yizhuang13, dair_v2x/yizhuang16, lumpi/client0, lumpi/client1,
              lumpi/client2, lumpi/client3, lumpi/client4, ips300/PC1, ips300/PC2]
    unseen_clients: [campus/rsu1, campus/rsu2, campus/rsu3]
  model: {backbone: flownet3d}
  fl:
    algorithm: fedavg
    stragglers:
      policy: deadline
      deadline_s: 10.0  # on the simulated clock: download + local steps + upload of the encoded update
      default_profile: urban
      profiles:
        urban: {step_s: 1.0, down_mbps: 200.0, up_mbps: 100.0, availability: 1.0, jitter: 0.1}
        rural: {step_s: 2.0, down_mbps: 20.0, up_mbps: 0.5, availability: 1.0, jitter: 0.3}
      assign:  # the LUMPI and IPS300+ RSUs on a cellular uplink
        lumpi/client0: rural
        lumpi/client1: rural
        lumpi/client2: rural
        lumpi/client3: rural
        lumpi/client4: rural
        ips300/PC1: rural
        ips300/PC2: rural
  runtime: {clients_per_actor: auto}
grid:
  fl.compression:  # one axis: each value is the whole fl.compression section of a trial
    - {upload: none}
    - {upload: bf16}
    - {upload: int8}
    - {upload: topk:0.1+int8, error_feedback: true}  # error feedback where top-k's sparsification loses most
    - {upload: "qsgd:16:512"}
