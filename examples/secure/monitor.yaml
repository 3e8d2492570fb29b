# A monitor of a secured deployment: a zenoh client of the router over mutual TLS, with the monitor certificate.
#   rbpose watch --config examples/secure/monitor.yaml   (or rbpose view)
zenoh:
  mode: client
  connect: [tls/localhost:7447]
  listen: []                # no plain listener: every link goes through the router's TLS endpoint
  multicast: false
security:
  ca: certs/ca.pem
  cert: certs/monitor.pem
  key: certs/monitor.key
