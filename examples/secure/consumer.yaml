# A consumer of a secured deployment: a zenoh client of the router over mutual TLS, with the consumer certificate.
#   python examples/print_poses.py --config examples/secure/consumer.yaml
zenoh:
  mode: client
  connect: [tls/localhost:7447]
  listen: []                # no plain listener: every link goes through the router's TLS endpoint
  multicast: false
security:
  ca: certs/ca.pem
  cert: certs/consumer.pem
  key: certs/consumer.key
