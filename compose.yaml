# facefind on Docker: `docker compose up` starts the ptz system (router, learner, actors, evaluator,
# recorder, camera emulator, bridge); `docker compose up --scale actor=4` runs more actors.
# Real camera: `docker compose -f compose.yaml -f compose.camera.yaml --profile camera up` (see README).
# Every command line here is also run by tests/test_compose.py, with tcp/router:7447 mapped to loopback, and
# the whole file by tests/compose_real/run.py (`make compose-test`) on a real Docker engine. docs/compose.md.
# Variables (all optional):
#   FACEFIND_ZENOH_IMAGE  the router image (default eclipse/zenoh:1.10.2, the eclipse-zenoh Python package's)
#   FACEFIND_ROUTER_BIND  the host address the router's port 7447 is published on (default 127.0.0.1: this
#                         machine only; 0.0.0.0 lets actors on other machines connect)
#   FACEFIND_BASE_IMAGE   the facefind image's base (default python:3.11-slim)
#   FACEFIND_EVAL_EVERY   the evaluator evaluates every this many updates (default 5000)
#   FACEFIND_RECORD_MAX_MB  the recording's retention: oldest files deleted past this many MB (default 2048)
name: facefind

x-facefind: &facefind
  image: facefind:latest
  build:
    context: .
    args:
      BASE_IMAGE: ${FACEFIND_BASE_IMAGE:-python:3.11-slim}
  restart: unless-stopped
  depends_on:
    secrets:
      condition: service_completed_successfully
    router:
      condition: service_started
    capture:
      condition: service_completed_successfully
  volumes:
    - data:/data
    - runs:/runs
    - secrets:/secrets:ro
  environment:
    FACEFIND_DATA: /data
    FACEFIND_SECRETS: /secrets  # bus credentials, one identity per role (docs/security.md)

services:
  # One-shot: the bus credentials and the router's auth + access-control config, into the secrets volume.
  # Idempotent: existing credentials are kept, so a restart or a second `up` changes nothing.
  secrets:
    <<: *facefind
    restart: "no"
    depends_on: []
    volumes:
      - secrets:/secrets
    command: ["facefind", "secrets", "init", "/secrets"]

  router:
    image: ${FACEFIND_ZENOH_IMAGE:-eclipse/zenoh:1.10.2}
    restart: unless-stopped
    depends_on:
      secrets:
        condition: service_completed_successfully
    volumes:
      - secrets:/secrets:ro
    # router.json5 is a zenohd config (usrpwd auth against /secrets/users.txt, access control per role).
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting", "-c", "/secrets/router.json5"]
    ports:
      - "${FACEFIND_ROUTER_BIND:-127.0.0.1}:7447:7447"

  capture:
    <<: *facefind
    restart: "no"
    depends_on: []
    command: ["facefind", "capture", "--rig", "ptz", "--persons", "0", "--out", "/data/ptz-p0.mcap"]

  learner:
    <<: *facefind
    command: ["python", "-m", "services.learner", "--rig", "ptz", "--connect", "tcp/router:7447",
              "--run-dir", "/runs/ptz"]
    healthcheck:
      test: ["CMD", "facefind", "alive", "learner", "--rig", "ptz", "--connect", "tcp/router:7447"]
      interval: 15s
      timeout: 10s
      retries: 4

  actor:
    <<: *facefind
    command: ["python", "-m", "services.actor", "--rig", "ptz", "--connect", "tcp/router:7447",
              "--env", "replay", "--dataset", "/data/ptz-p0.mcap", "--epsilon", "linear", "--id", "auto"]
    healthcheck:
      test: ["CMD", "facefind", "alive", "auto", "--rig", "ptz", "--connect", "tcp/router:7447"]
      interval: 15s
      timeout: 10s
      retries: 4

  # Every step of the live-sim actor, the emulator and the bridge renders a frame: a low CPU weight gives
  # the learner the cores first, as `facefind up` does with nice 10 (docs/operations.md, CPU priority).
  actor-sim:
    <<: *facefind
    cpu_shares: 128
    command: ["python", "-m", "services.actor", "--rig", "ptz", "--connect", "tcp/router:7447",
              "--env", "sim", "--persons", "0", "--id", "actor-sim", "--epsilon", "linear"]

  evaluator:
    <<: *facefind
    command: ["python", "-m", "services.actor", "--rig", "ptz", "--connect", "tcp/router:7447",
              "--evaluate", "--dataset", "/data/ptz-p0.mcap", "--best-dir", "/runs/ptz/checkpoint/best",
              "--eval-every", "${FACEFIND_EVAL_EVERY:-5000}"]

  recorder:
    <<: *facefind
    command: ["python", "-m", "services.recorder", "--rig", "ptz", "--connect", "tcp/router:7447",
              "--out", "/runs/ptz/recording", "--max-total-mb", "${FACEFIND_RECORD_MAX_MB:-2048}"]

  # The Foxglove live view (docs/liveview.md): open ws://localhost:8765 in Foxglove or Lichtblick.
  liveview:
    <<: *facefind
    command: ["python", "-m", "services.liveview", "--rig", "ptz", "--connect", "tcp/router:7447",
              "--host", "0.0.0.0"]
    ports:
      - "127.0.0.1:8765:8765"

  camera-emulator:
    <<: *facefind
    cpu_shares: 128
    depends_on: []
    command: ["python", "-m", "services.camera_emulator", "--host", "0.0.0.0", "--persons", "0",
              "--time-scale", "0.25"]
    # VISCA has no authentication: the camera is reachable from the bridge only (docs/security.md).
    networks: [camera]
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8080/state')"]
      interval: 10s
      timeout: 5s
      retries: 6

  bridge:
    <<: *facefind
    cpu_shares: 128
    depends_on:
      secrets:
        condition: service_completed_successfully
      router:
        condition: service_started
      camera-emulator:
        condition: service_started
    command: ["python", "-m", "services.ptz_bridge", "--connect", "tcp/router:7447", "--mode", "collect",
              "--camera", "visca-udp://camera-emulator:52381", "--video", "http://camera-emulator:8080/stream.mjpg"]
    networks: [default, camera]

networks:
  default:
  # The camera's own network: the emulator and the bridge, nothing else, no way out (a real camera: its own
  # VLAN or a point-to-point link to the bridge host, docs/security.md).
  camera:
    internal: true

volumes:
  data:
  runs:
  secrets:
