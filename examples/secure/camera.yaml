# A camera of a secured deployment: a zenoh client of the router over mutual TLS, with the camera certificate.
#   rbpose camera --config examples/secure/camera.yaml --camera cam0 --source synthetic --loop
zenoh:
  mode: client
  connect: [tls/localhost:7447]
  listen: []                # no plain listener: every link goes through the router's TLS endpoint
  multicast: false
security:
  ca: certs/ca.pem
  cert: certs/camera.pem
  key: certs/camera.key
