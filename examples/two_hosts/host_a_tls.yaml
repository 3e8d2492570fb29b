# Host A of a two-host deployment with mutual TLS and access control (see host_a.yaml for the plain one).
#   ROUTER_HOSTS="localhost 127.0.0.1 10.231.0.1" examples/secure/make_certs.sh examples/two_hosts/certs
#   host A: rbpose up --config examples/two_hosts/host_a_tls.yaml
#   host B: rbpose up --config examples/two_hosts/host_b_tls.yaml   (copy certs/ca.pem, router.*, gpu.* there)
# The router certificate must name every address it is dialled at: localhost for local clients, host A's
# address for host B's router (ROUTER_HOSTS). Both routers hold the router certificate; each router's access
# control lets the other router (common name "router") forward everything in rbpose/@v1, and gives its local
# clients only their role's traffic.
zenoh:
  mode: client
  connect: [tls/localhost:7447]
  listen: []                # no plain listener: every link goes through the router's TLS endpoint
  multicast: false
  shared_memory: false
router:
  listen: [tls/0.0.0.0:7447]    # local clients (tls/localhost) and host B's router (tls/10.231.0.1)
filter:
  workers: 1
cameras:
  - {id: cam0, source: synthetic, objects: 006_mustard_bottle, frames: 300, fps: 30, loop: true, jpeg: 90}
tracks:
  - {track: t1, object: 006_mustard_bottle, camera: cam0, bbox: [250, 150, 120, 180]}
security:
  ca: certs/ca.pem          # paths relative to this file's folder
  identities:
    router: {cert: certs/router.pem, key: certs/router.key}
    filter: {cert: certs/filter.pem, key: certs/filter.key}
    camera: {cert: certs/camera.pem, key: certs/camera.key}
    client: {cert: certs/client.pem, key: certs/client.key}
    consumer: {cert: certs/consumer.pem, key: certs/consumer.key}
    monitor: {cert: certs/monitor.pem, key: certs/monitor.key}
  access_control:
    router: [router]
    camera: [camera]
    filter: [filter]
    client: [client]
    consumer: [consumer]
    monitor: [monitor]
