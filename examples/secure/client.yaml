# A client of a secured deployment: a zenoh client of the router over mutual TLS, with the client certificate.
#   rbpose track --config examples/secure/client.yaml ...
zenoh:
  mode: client
  connect: [tls/localhost:7447]
  listen: []                # no plain listener: every link goes through the router's TLS endpoint
  multicast: false
security:
  ca: certs/ca.pem
  cert: certs/client.pem
  key: certs/client.key
