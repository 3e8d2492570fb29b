# A gpu of a secured deployment: a zenoh client of the router over mutual TLS, with the gpu certificate.
#   rbpose gpu-worker --config examples/secure/gpu.yaml --id gpu0
zenoh:
  mode: client
  connect: [tls/localhost:7447]
  listen: []                # no plain listener: every link goes through the router's TLS endpoint
  multicast: false
security:
  ca: certs/ca.pem
  cert: certs/gpu.pem
  key: certs/gpu.key
