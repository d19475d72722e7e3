# facecast on one host: a zenoh router, a one-shot enrolment, the analyzer on the gamer's machine
# and a headless renderer. `docker compose up` enrols the studio's synthetic gamer into the shared
# volume (once; later starts find it there), then streams it: the live page is on
# http://localhost:8080. For real webcams see the analyzer's commented devices and command below.
#
# The enrolment's sizes can be shrunk for a quick try (the defaults are full size), and the synthetic
# gamer's frame rate lowered for a slow machine (its scripted performance lasts 10 s, then loops):
#   FACECAST_ENROL_K=8 FACECAST_ENROL_HDB_FRAMES=80 FACECAST_ENROL_BUDGET=0 FACECAST_ENROL_FOLLOW=10 \
#   FACECAST_FPS=10 docker compose up

x-facecast: &facecast
  image: facecast:latest
  build:
    context: .
    dockerfile: Dockerfile
  volumes:
    - facecast-data:/data
  environment:
    OPENBLAS_NUM_THREADS: "1"
    FACECAST_AVATARS: /data/avatars
    FACECAST_PROFILES: /data/profiles
    FACECAST_CACHE: /data/cache

services:
  router:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    command: ["--no-multicast-scouting", "--listen", "tcp/0.0.0.0:7447"]
    ports:
      - "7447:7447"
    healthcheck:
      test: ["CMD-SHELL", "nc -z 127.0.0.1 7447"]
      interval: 2s
      timeout: 2s
      retries: 15

  enroll:
    <<: *facecast
    restart: "no"
    command: ["enroll", "gamer", "--player", "gamer", "--synthetic", "--avatars", "cartoon",
              "--avatars-dir", "/data/avatars", "--profiles", "/data/profiles", "--cache", "/data/cache",
              "--k", "${FACECAST_ENROL_K:-28}", "--hdb-frames", "${FACECAST_ENROL_HDB_FRAMES:-4000}",
              "--budget", "${FACECAST_ENROL_BUDGET:-6000}", "--follow-frames", "${FACECAST_ENROL_FOLLOW:-400}",
              "--if-missing", "--quiet"]

  analyzer:
    <<: *facecast
    restart: unless-stopped
    depends_on:
      router:
        condition: service_healthy
      enroll:
        condition: service_completed_successfully
    command: ["analyzer", "--connect", "tcp/router:7447", "--session", "lobby",
              "--player", "gamer", "--synthetic", "--fps", "${FACECAST_FPS:-25}",
              "--profiles", "/data/profiles"]
    # Real webcams: pass the two cameras through and name them.
    # devices:
    #   - /dev/video0:/dev/video0
    #   - /dev/video2:/dev/video2
    # command: ["analyzer", "--connect", "tcp/router:7447", "--session", "lobby",
    #           "--player", "gamer", "--cameras", "0,2", "--rig", "/data/rig.json",
    #           "--profiles", "/data/profiles"]

  renderer:
    <<: *facecast
    restart: unless-stopped
    depends_on:
      router:
        condition: service_healthy
      enroll:
        condition: service_completed_successfully
    ports:
      - "8080:8080"
    command: ["renderer", "--connect", "tcp/router:7447", "--session", "lobby",
              "--avatars-dir", "/data/avatars", "--http", "0.0.0.0:8080"]
    healthcheck:
      test: ["CMD", "python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8080/status.json', timeout=2)"]
      interval: 5s
      timeout: 3s
      retries: 12

volumes:
  facecast-data:
