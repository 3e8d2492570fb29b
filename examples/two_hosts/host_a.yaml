# Host A (camera side) of a two-host deployment: its router, a filter worker, a camera and a track.
#   host A: rbpose up --config examples/two_hosts/host_a.yaml
#   host B: rbpose up --config examples/two_hosts/host_b.yaml       (the GPU worker; its router dials A's)
# 10.231.0.1 is host A's address in tests/reliability/test_two_hosts.py (two network namespaces on one machine):
# put your host A's address in host_b.yaml. Local services are clients of their own host's router.
zenoh:
  mode: client
  connect: [tcp/127.0.0.1:7447]
  multicast: false
  shared_memory: false      # across hosts there is no shared memory (and the test's namespaces share /dev/shm)
router:
  listen: [tcp/0.0.0.0:7447]    # local clients on loopback, host B's router on 10.231.0.1
filter:
  workers: 1
cameras:                    # JPEG across hosts: large messages sent with DROP are lost more often on real links
  - {id: cam0, source: synthetic, objects: 006_mustard_bottle, frames: 300, fps: 30, loop: true, jpeg: 90}
tracks:
  - {track: t1, object: 006_mustard_bottle, camera: cam0, bbox: [250, 150, 120, 180]}
