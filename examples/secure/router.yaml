# The router of a secured deployment: mutual TLS on its only (tls/) endpoint and the access-control list.
#   examples/secure/make_certs.sh examples/secure/certs
#   rbpose router --config examples/secure/router.yaml --listen tls/localhost:7447
# (use the host name the router certificate was made for: ROUTER_HOSTS="host.example 10.0.0.5" make_certs.sh)
zenoh:
  mode: router
  listen: [tls/localhost:7447]
  connect: []
  multicast: false
security:
  ca: certs/ca.pem          # relative to this file's folder
  cert: certs/router.pem
  key: certs/router.key
  access_control:           # role -> certificate common names (see common/security.py for what each may do)
    camera: [camera]
    gpu: [gpu]
    filter: [filter]
    client: [client]
    consumer: [consumer]
    monitor: [monitor]
