# Asynchronous FL on the simulated clock (fl.mode: async; fedrsu.fl.asynchronous): synchronous FedAvg with no
# straggler policy, a round deadline and over-selection against FedBuff (K = 3, 10 updates per server step) and
# FedAsync (K = 1), on a mix of urban RSUs (fibre) and rural RSUs (cellular uplink, slower compute), with the
# rural RSUs always or only partly available. Compare them on the clock: the report's time-to-accuracy plot
# (seen epe3d against simulated seconds), not per round, since a server step of K updates is not a round.
#   python -m fedrsu.sweep --grid sweeps/async.yaml --preset laptop --set seed=0
name: async
description: Sync FedAvg (none / deadline / overselect) vs FedBuff (K=3, 10) and FedAsync, urban/rural RSUs, full/partial availability
experiment: fedrsu-async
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
    # fl.rounds is the preset's (laptop: 8): sync rounds of 14 clients; async server steps of K updates (FedAsync,
    # K = 1, covers the least work: --set fl.rounds=... for a longer clock)
    async: {concurrency: 7, staleness: polynomial, staleness_a: 0.5}
    stragglers:
      deadline_s: 12.0  # the deadline policy's round length, on the simulated clock
      overselect: 1.3
      default_profile: urban
      profiles:
        urban: {step_s: 1.0, down_mbps: 200.0, up_mbps: 100.0, availability: 1.0, jitter: 0.1}
        rural: {step_s: 2.0, down_mbps: 20.0, up_mbps: 5.0, availability: 1.0, jitter: 0.3}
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
  fl.mode: [sync, async]
  fl.stragglers.policy: [none, deadline, overselect]
  fl.async.buffer_size: [1, 3, 10]
  fl.stragglers.profiles.rural.availability: [1.0, 0.7]
exclude:
  - {fl.mode: sync, fl.async.buffer_size: 3}  # buffer_size means nothing to a synchronous round
  - {fl.mode: sync, fl.async.buffer_size: 10}
  - {fl.mode: async, fl.stragglers.policy: deadline}  # the asynchronous trials start every client they draw
  - {fl.mode: async, fl.stragglers.policy: overselect}
