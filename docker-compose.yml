# leafbot's deployment: docs/deploy.md explains it step by step.
#
#   robot:   docker-compose --profile robot up -d     router, camera, arm, cutter
#   laptop:  LEAFBOT_ROBOT_HOST=<robot address> docker-compose --profile laptop up -d
#                                                     perception, orchestrator, recorder
#   sim:     docker-compose --profile sim up -d       the whole simulated system on one host
#
# Every container uses the host's network (network_mode: host): the robot's router listens on
# TCP 7447 of the robot, its services connect to it on loopback, and the laptop's services
# connect to it over the network. Every leafbot service is healthy when its liveliness token
# leafbot/<robot>/alive/<service> is on the bus (python -m leafbot.healthcheck); every
# container restarts unless stopped. Variables (all optional except LEAFBOT_ROBOT_HOST on the
# laptop): LEAFBOT_ROBOT (robot id, default r1), LEAFBOT_ROBOT_HOST, LEAFBOT_ROBOT_PROTO and
# LEAFBOT_ROBOT_PORT (tcp and 7447; tls and 7443 when secured), LEAFBOT_TAG (image tag),
# ZENOH_TAG (eclipse/zenoh tag), LEAFBOT_ROUTER_CONFIG (a file in config/zenoh/),
# LEAFBOT_CUTTER_DEVICE (the Arduino Due's serial device), LEAFBOT_RECORDINGS (host folder).

x-leafbot: &leafbot
  network_mode: host
  restart: unless-stopped
  stop_grace_period: 30s
  init: true
  environment: &leafbot-env
    LEAFBOT_ROBOT: ${LEAFBOT_ROBOT:-r1}
    LEAFBOT_ZENOH__MODE: client
  logging:
    driver: json-file
    options: { max-size: "20m", max-file: "5" }

# The laptop's services: a 3 s lease with keep-alives (a dead Wi-Fi link is noticed within
# seconds) and reconnection for ever (config/zenoh/laptop-client.json5; --connect names
# the robot).
x-laptop-env: &laptop-env
  <<: *leafbot-env
  LEAFBOT_ZENOH__CONFIG_FILE: /etc/leafbot/config/zenoh/laptop-client.json5

x-health-robot: &health-robot
  interval: 10s
  timeout: 8s
  retries: 3
  start_period: 60s

services:
  # --- robot ------------------------------------------------------------------------------
  router:
    image: eclipse/zenoh:${ZENOH_TAG:-1.10.2}
    profiles: [robot, sim]
    network_mode: host
    restart: unless-stopped
    init: true
    # the REST plugin on loopback only, for the health check
    command:
      - "-c"
      - "/etc/leafbot/zenoh/${LEAFBOT_ROUTER_CONFIG:-robot-router.json5}"
      - "--rest-http-port"
      - "127.0.0.1:8000"
    volumes:
      - ./config/zenoh:/etc/leafbot/zenoh:ro
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/local/router"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 5s

  camera:
    <<: *leafbot
    image: leafbot/camera:${LEAFBOT_TAG:-latest}
    build: { context: ., target: camera }
    profiles: [robot]
    command: ["camera", "--set", "camera.backend=\"realsense\""]
    devices:
      - /dev/bus/usb:/dev/bus/usb
    depends_on:
      router: { condition: service_healthy }
    healthcheck:
      <<: *health-robot
      test: ["CMD", "python", "-m", "leafbot.healthcheck", "camera", "--quiet"]

  arm:
    <<: *leafbot
    image: leafbot/arm:${LEAFBOT_TAG:-latest}
    build: { context: ., target: arm }
    profiles: [robot, sim]
    command: ["arm"]
    depends_on:
      router: { condition: service_healthy }
    healthcheck:
      <<: *health-robot
      test: ["CMD", "python", "-m", "leafbot.healthcheck", "arm", "--quiet"]

  cutter:
    <<: *leafbot
    image: leafbot/cutter:${LEAFBOT_TAG:-latest}
    build: { context: ., target: cutter }
    profiles: [robot]
    command: ["cutter", "--port", "/dev/leafbot-cutter"]
    devices:
      - ${LEAFBOT_CUTTER_DEVICE:-/dev/ttyACM0}:/dev/leafbot-cutter
    depends_on:
      router: { condition: service_healthy }
    healthcheck:
      <<: *health-robot
      test: ["CMD", "python", "-m", "leafbot.healthcheck", "cutter", "--quiet"]

  # --- laptop -----------------------------------------------------------------------------
  perception:
    <<: *leafbot
    image: leafbot/perception:${LEAFBOT_TAG:-latest}
    build: { context: ., target: perception }
    profiles: [laptop, sim]
    environment: *laptop-env
    command: ["perception", "--connect", "${LEAFBOT_ROBOT_PROTO:-tcp}/${LEAFBOT_ROBOT_HOST:-127.0.0.1}:${LEAFBOT_ROBOT_PORT:-7447}"]
    healthcheck:
      <<: *health-robot
      test:
        - "CMD"
        - "python"
        - "-m"
        - "leafbot.healthcheck"
        - "perception"
        - "--quiet"
        - "--connect"
        - "${LEAFBOT_ROBOT_PROTO:-tcp}/${LEAFBOT_ROBOT_HOST:-127.0.0.1}:${LEAFBOT_ROBOT_PORT:-7447}"

  orchestrator:
    <<: *leafbot
    image: leafbot/orchestrator:${LEAFBOT_TAG:-latest}
    build: { context: ., target: orchestrator }
    profiles: [laptop, sim]
    environment: *laptop-env
    command: ["orchestrator", "--connect", "${LEAFBOT_ROBOT_PROTO:-tcp}/${LEAFBOT_ROBOT_HOST:-127.0.0.1}:${LEAFBOT_ROBOT_PORT:-7447}"]
    healthcheck:
      <<: *health-robot
      test:
        - "CMD"
        - "python"
        - "-m"
        - "leafbot.healthcheck"
        - "orchestrator"
        - "--quiet"
        - "--connect"
        - "${LEAFBOT_ROBOT_PROTO:-tcp}/${LEAFBOT_ROBOT_HOST:-127.0.0.1}:${LEAFBOT_ROBOT_PORT:-7447}"

  recorder:
    <<: *leafbot
    image: leafbot/recorder:${LEAFBOT_TAG:-latest}
    build: { context: ., target: recorder }
    profiles: [laptop, sim]
    environment: *laptop-env
    command:
      - "recorder"
      - "--connect"
      - "${LEAFBOT_ROBOT_PROTO:-tcp}/${LEAFBOT_ROBOT_HOST:-127.0.0.1}:${LEAFBOT_ROBOT_PORT:-7447}"
      - "--out"
      - "/var/lib/leafbot/recordings/session.mcap"
    volumes:
      - ${LEAFBOT_RECORDINGS:-./recordings}:/var/lib/leafbot/recordings
    # the recorder finishes its MCAP file on SIGTERM: give it time
    stop_grace_period: 60s
    healthcheck:
      <<: *health-robot
      test:
        - "CMD"
        - "python"
        - "-m"
        - "leafbot.healthcheck"
        - "recorder"
        - "--quiet"
        - "--connect"
        - "${LEAFBOT_ROBOT_PROTO:-tcp}/${LEAFBOT_ROBOT_HOST:-127.0.0.1}:${LEAFBOT_ROBOT_PORT:-7447}"

  # --- simulation: the world and the stand-ins for the camera and the cutter ----------------
  world:
    <<: *leafbot
    image: leafbot/world:${LEAFBOT_TAG:-latest}
    build: { context: ., target: world }
    profiles: [sim]
    command: ["world"]
    depends_on:
      router: { condition: service_healthy }
    healthcheck:
      <<: *health-robot
      test: ["CMD", "python", "-m", "leafbot.healthcheck", "world", "--quiet"]

  sim-camera:
    <<: *leafbot
    image: leafbot/camera:${LEAFBOT_TAG:-latest}
    build: { context: ., target: camera }
    profiles: [sim]
    command: ["camera", "--set", "camera.backend=\"synthetic\""]
    depends_on:
      router: { condition: service_healthy }
      world: { condition: service_healthy }
    healthcheck:
      <<: *health-robot
      test: ["CMD", "python", "-m", "leafbot.healthcheck", "camera", "--quiet"]

  sim-cutter:
    <<: *leafbot
    image: leafbot/cutter:${LEAFBOT_TAG:-latest}
    build: { context: ., target: cutter }
    profiles: [sim]
    command: ["cutter", "--set", "cutter.backend=\"emulator\""]
    depends_on:
      router: { condition: service_healthy }
    healthcheck:
      <<: *health-robot
      test: ["CMD", "python", "-m", "leafbot.healthcheck", "cutter", "--quiet"]
