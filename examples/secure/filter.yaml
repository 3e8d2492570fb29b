# A filter of a secured deployment: a zenoh client of the router over mutual TLS, with the filter certificate.
#   rbpose filter-worker --config examples/secure/filter.yaml --id filter0
zenoh:
  mode: client
  connect: [tls/localhost:7447]
  listen: []                # no plain listener: every link goes through the router's TLS endpoint
  multicast: false
security:
  ca: certs/ca.pem
  cert: certs/filter.pem
  key: certs/filter.key
