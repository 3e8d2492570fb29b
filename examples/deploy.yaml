# A one-host deployment for `rbpose up --config examples/deploy.yaml`: a router, a GPU worker, one filter
# worker and a synthetic camera; every service is a client of the router.
zenoh:
  mode: client
  connect: [tcp/127.0.0.1:7447]
  multicast: false
router:
  listen: [tcp/127.0.0.1:7447]
gpu_worker:
  id: gpu0
  # models: [006_mustard_bottle]   # default: every shipped model
filter:
  workers: 1
  params: {n_particles: 100}
cameras:
  - {id: cam0, source: synthetic, objects: 006_mustard_bottle, frames: 300, fps: 30, loop: true}
  # a RealSense with depth aligned to colour (the tracker then uses it, docs/algorithm.md §18):
  # - {id: cam1, source: realsense, serial: "123456789012", depth: true}
