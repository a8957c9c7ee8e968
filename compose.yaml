# facefind on Docker: `docker compose up` starts the ptz system (router, learner, actors, evaluator,
# recorder, camera emulator, bridge); `docker compose up --scale actor=4` runs more actors.
# Real camera: `docker compose -f compose.yaml -f compose.camera.yaml --profile camera up` (see README).
# Every command line here is also run by tests/test_compose.py, with tcp/router:7447 mapped to loopback.
name: facefind

x-facefind: &facefind
  image: facefind:latest
  build: .
  restart: unless-stopped
  depends_on:
    router:
      condition: service_started
    capture:
      condition: service_completed_successfully
  volumes:
    - data:/data
    - runs:/runs
  environment:
    FACEFIND_DATA: /data

services:
  router:
    image: eclipse/zenoh:1.1.0
    restart: unless-stopped
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports:
      - "7447:7447"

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

  actor-sim:
    <<: *facefind
    command: ["python", "-m", "services.actor", "--rig", "ptz", "--connect", "tcp/router:7447",
              "--env", "sim", "--persons", "0", "--id", "actor-sim", "--epsilon", "linear"]

  evaluator:
    <<: *facefind
    command: ["python", "-m", "services.actor", "--rig", "ptz", "--connect", "tcp/router:7447",
              "--evaluate", "--dataset", "/data/ptz-p0.mcap", "--best-dir", "/runs/ptz/checkpoint/best"]

  recorder:
    <<: *facefind
    command: ["python", "-m", "services.recorder", "--rig", "ptz", "--connect", "tcp/router:7447",
              "--out", "/runs/ptz/recording"]

  camera-emulator:
    <<: *facefind
    depends_on: []
    command: ["python", "-m", "services.ptz_bridge.simcam", "--host", "0.0.0.0", "--persons", "0",
              "--time-scale", "0.25"]
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8080/state')"]
      interval: 10s
      timeout: 5s
      retries: 6

  bridge:
    <<: *facefind
    depends_on:
      router:
        condition: service_started
      camera-emulator:
        condition: service_started
    command: ["python", "-m", "services.ptz_bridge", "--connect", "tcp/router:7447", "--mode", "collect",
              "--camera", "visca-udp://camera-emulator:52381", "--video", "http://camera-emulator:8080/stream.mjpg"]

volumes:
  data:
  runs:
