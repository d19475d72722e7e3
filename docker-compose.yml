# facecast on one host: a zenoh router, the analyzer on the gamer's machine, a headless renderer.
# `docker compose up` streams the studio's synthetic gamer; for real webcams see the analyzer's
# commented devices and command below.
services:
  router:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    command: ["--no-multicast-scouting", "--listen", "tcp/0.0.0.0:7447"]
    ports:
      - "7447:7447"

  analyzer:
    build:
      context: .
      dockerfile: services/analyzer/Dockerfile
    depends_on:
      - router
    volumes:
      - facecast-data:/data
    command: ["analyzer", "--connect", "tcp/router:7447", "--session", "lobby",
              "--player", "gamer", "--synthetic", "--profiles", "/data/profiles"]
    # Real webcams: pass the two cameras through and name them.
    # devices:
    #   - /dev/video0:/dev/video0
    #   - /dev/video2:/dev/video2
    # command: ["analyzer", "--connect", "tcp/router:7447", "--session", "lobby",
    #           "--player", "gamer", "--cameras", "0,2", "--rig", "/data/rig.json",
    #           "--profiles", "/data/profiles"]

  renderer:
    build:
      context: .
      dockerfile: services/renderer/Dockerfile
    depends_on:
      - router
    ports:
      - "8080:8080"
    volumes:
      - facecast-data:/data
    command: ["renderer", "--connect", "tcp/router:7447", "--session", "lobby",
              "--http", "0.0.0.0:8080", "--out", "/data/renderer"]

volumes:
  facecast-data:
