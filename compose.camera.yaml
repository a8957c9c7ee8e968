# Real camera override: the bridge drives a real VISCA camera instead of the emulator.
#   FACEFIND_CAMERA=visca-udp://192.0.2.10:52381 FACEFIND_VIDEO=rtsp://192.0.2.10/stream \
#     docker compose -f compose.yaml -f compose.camera.yaml --profile camera up
# For RS-232, FACEFIND_CAMERA=/dev/ttyUSB0 and uncomment `devices`.
services:
  bridge-camera:
    image: facefind:latest
    profiles: ["camera"]
    restart: unless-stopped
    depends_on:
      secrets:
        condition: service_completed_successfully
      router:
        condition: service_started
    # devices:
    #   - /dev/ttyUSB0:/dev/ttyUSB0
    #   - /dev/video0:/dev/video0
    volumes:
      - runs:/runs
      - secrets:/secrets:ro
    environment:
      FACEFIND_SECRETS: /secrets
    command: ["python", "-m", "services.ptz_bridge", "--connect", "tcp/router:7447", "--mode", "collect",
              "--camera", "${FACEFIND_CAMERA:?set FACEFIND_CAMERA (serial device or visca-udp://host:52381)}",
              "--video", "${FACEFIND_VIDEO:?set FACEFIND_VIDEO (device index, /dev/videoN or a URL)}"]
