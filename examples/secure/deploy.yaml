# A secured one-host deployment in one file, each process with its own certificate:
#   examples/secure/make_certs.sh examples/secure/certs
#   rbpose up --config examples/secure/deploy.yaml
#   rbpose watch --config examples/secure/deploy.yaml        # takes the consumer certificate
# `rbpose up` gives every process this file; each takes the certificate of its role from security.identities
# (router, gpu, filter, camera; the track starter and `rbpose track` are clients), and the router enforces
# the access-control list below.
zenoh:
  mode: client
  connect: [tls/localhost:7447]
  listen: []                # no plain listener: every link goes through the router's TLS endpoint
  multicast: false
router:
  listen: [tls/localhost:7447]
gpu_worker:
  id: gpu0
filter:
  workers: 1
cameras:
  - {id: cam0, source: synthetic, objects: 006_mustard_bottle, frames: 300, fps: 30, loop: true}
security:
  ca: certs/ca.pem          # paths relative to this file's folder
  identities:
    router: {cert: certs/router.pem, key: certs/router.key}
    gpu: {cert: certs/gpu.pem, key: certs/gpu.key}
    filter: {cert: certs/filter.pem, key: certs/filter.key}
    camera: {cert: certs/camera.pem, key: certs/camera.key}
    client: {cert: certs/client.pem, key: certs/client.key}
    consumer: {cert: certs/consumer.pem, key: certs/consumer.key}
    monitor: {cert: certs/monitor.pem, key: certs/monitor.key}
  access_control:
    camera: [camera]
    gpu: [gpu]
    filter: [filter]
    client: [client]
    consumer: [consumer]
    monitor: [monitor]
