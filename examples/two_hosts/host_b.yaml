# Host B (GPU side) of a two-host deployment: its router, meshed with host A's, and the GPU worker.
#   host B: rbpose up --config examples/two_hosts/host_b.yaml       (see host_a.yaml)
zenoh:
  mode: client
  connect: [tcp/127.0.0.1:7447]
  multicast: false
  shared_memory: false
router:
  listen: [tcp/127.0.0.1:7447]  # local clients only
  connect: [tcp/10.231.0.1:7447]  # host A's router (put your host A's address here)
gpu_worker:
  id: gpu0
  models: [006_mustard_bottle]
