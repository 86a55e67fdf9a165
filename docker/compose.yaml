# dmp-coach on separate containers: the official zenoh router, the coaching service, two
# simulated robots and the API. From the repository root:
#
#   cp docker/.env.example docker/.env        # then change the passwords (here and in zenoh/credentials.txt)
#   docker compose -f docker/compose.yaml up --build
#
# Dashboard http://127.0.0.1:8000/, API docs http://127.0.0.1:8000/docs,
# Meshcat http://127.0.0.1:7000/static/ (one port per session from 7000).
# Everything is published on the host's 127.0.0.1 only. zenohd runs with user/password
# authentication and the access control list of zenoh/zenohd.json5: each container has its own
# identity (service, api, robot), docs/security.md.

name: dmp-coach

x-python: &python
  image: dmp-coach:latest
  build:                # every Python container runs this one image (built once, cached)
    context: ..
    dockerfile: docker/Dockerfile
  restart: unless-stopped
  depends_on:
    - zenohd
  stop_signal: SIGTERM
  stop_grace_period: 10s

services:
  zenohd:
    image: eclipse/zenohd:1.10.2   # same zenoh version as eclipse-zenoh in requirements.lock
    restart: unless-stopped
    command: ["-c", "/zenoh/zenohd.json5"]
    environment:
      RUST_LOG: info
    volumes:
      - ./zenoh/zenohd.json5:/zenoh/zenohd.json5:ro
      - ./zenoh/credentials.txt:/zenoh/credentials.txt:ro
    ports:
      # For coach clients on the host (gestures over zenoh): loopback only.
      - "127.0.0.1:7447:7447"

  service:
    <<: *python
    # Meshcat servers must accept connections from outside the container (0.0.0.0 inside);
    # the host publishes them on 127.0.0.1 only (below).
    command: ["service", "--connect", "tcp/zenohd:7447", "--data-dir", "/data", "--service-id", "main",
              "--meshcat", "--meshcat-host", "0.0.0.0", "--meshcat-port", "7000"]
    environment:
      DMP_COACH_ZENOH_USER: service
      DMP_COACH_ZENOH_PASSWORD: ${DMP_COACH_SERVICE_PASSWORD:-change-me-service}
    # lets the scheduler thread take SCHED_FIFO priority (README, "Control loop")
    cap_add: [SYS_NICE]
    volumes:
      - coach-data:/data
    ports:
      - "127.0.0.1:7000-7009:7000-7009"

  sim-planar3:
    <<: *python
    command: ["sim", "--robot", "planar3", "--id", "planar3", "--connect", "tcp/zenohd:7447"]
    environment: &robot-credentials
      DMP_COACH_ZENOH_USER: robot
      DMP_COACH_ZENOH_PASSWORD: ${DMP_COACH_ROBOT_PASSWORD:-change-me-robot}
    depends_on:
      - zenohd
      - service

  sim-talos:
    <<: *python
    command: ["sim", "--robot", "talos_left_arm", "--id", "talos_left_arm", "--connect", "tcp/zenohd:7447"]
    environment: *robot-credentials
    depends_on:
      - zenohd
      - service

  api:
    <<: *python
    command: ["api", "--connect", "tcp/zenohd:7447", "--host", "0.0.0.0", "--port", "8000", "--service-id", "main"]
    environment:
      DMP_COACH_ZENOH_USER: api
      DMP_COACH_ZENOH_PASSWORD: ${DMP_COACH_API_PASSWORD:-change-me-api}
    depends_on:
      - zenohd
      - service
    ports:
      - "127.0.0.1:8000:8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/health', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 5

volumes:
  coach-data:
