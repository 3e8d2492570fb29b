# Host B of a two-host deployment with mutual TLS and access control (see host_a_tls.yaml).
#   host B: rbpose up --config examples/two_hosts/host_b_tls.yaml
zenoh:
  mode: client
  connect: [tls/localhost:7447]
  listen: []
  multicast: false
  shared_memory: false
router:
  listen: [tls/localhost:7447]      # local clients only
  connect: [tls/10.231.0.1:7447]    # host A's router (its certificate must name this address)
gpu_worker:
  id: gpu0
  models: [006_mustard_bottle]
security:
  ca: certs/ca.pem
  identities:
    router: {cert: certs/router.pem, key: certs/router.key}
    gpu: {cert: certs/gpu.pem, key: certs/gpu.key}
  access_control:
    router: [router]
    gpu: [gpu]
