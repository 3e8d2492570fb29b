# rbpose on one host with Docker Compose: a Zenoh router, the GPU worker, two filter workers and (profile
# `synthetic`) a synthetic camera, (profile `view`) an overlay-video consumer. Every service is a client of the
# router. From the repository root:
#   docker compose -f docker/compose.yaml up --build                        # router, GPU worker, filters
#   docker compose -f docker/compose.yaml --profile synthetic up --build    # ... and a synthetic camera
# See docker/README.md.
name: rbpose

x-bus: &bus
  RBPOSE_ZENOH_MODE: client
  RBPOSE_ZENOH_CONNECT: tcp/router:7447
  RBPOSE_ZENOH_MULTICAST: "0"
  # Zenoh shared memory needs a shared /dev/shm; containers do not share one.
  RBPOSE_ZENOH_SHM: "0"

x-cpu: &cpu
  image: rbpose-cpu:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile.cpu
  restart: unless-stopped
  depends_on: [router]
  environment: *bus

services:
  router:
    image: rbpose-cpu:latest
    build:
      context: ..
      dockerfile: docker/Dockerfile.cpu
    restart: unless-stopped
    command: ["rbpose", "router", "--listen", "tcp/0.0.0.0:7447"]
    ports: ["7447:7447"]   # other hosts' routers and clients connect here

  gpu-worker:
    image: rbpose-gpu:latest
    build:
      context: ..
      dockerfile: docker/Dockerfile.gpu
    restart: unless-stopped
    depends_on: [router]
    environment: *bus
    command: ["rbpose", "gpu-worker", "--id", "gpu0", "--device", "cuda"]
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

  filter-0:
    <<: *cpu
    command: ["rbpose", "filter-worker", "--id", "filter0"]

  filter-1:
    <<: *cpu
    command: ["rbpose", "filter-worker", "--id", "filter1"]

  camera:
    <<: *cpu
    profiles: [synthetic]
    command: ["rbpose", "camera", "--source", "synthetic", "--camera", "cam0", "--objects", "006_mustard_bottle",
              "--frames", "300", "--fps", "30", "--loop", "--jpeg", "90", "--wait-roles", "gpu,filter"]

  view:
    <<: *cpu
    profiles: [view]
    restart: "no"
    command: ["rbpose", "view", "--camera", "cam0", "--out", "/runs/overlay.mp4", "--duration", "60"]
    volumes: ["../runs:/runs"]
