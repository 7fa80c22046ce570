# dve on one Docker host: the server and its clients, each a container of the same image.
#
#   docker compose up -d --build              server, bot client, tracker, haptic, recorder
#   docker compose up -d --scale client=20    twenty bot avatars
#   docker compose --profile loadtest run --rm loadtest    report in the loadtest volume
#
# Multicast between containers: every service sits on the one bridge network `dve`, where
# the kernel's bridge forwards multicast from container to container. The server binds its
# fixed address there and sends with TTL 1 (DVE_IFACE / DVE_TTL, see dve/server/config.py);
# the clients take the interface by flag (0.0.0.0: the container's own bridge interface).
# Nothing is published outside the host except the metrics port, on 127.0.0.1 only.
name: dve

x-dve: &dve
  image: dve:latest
  build: .
  networks: [dve]
  restart: on-failure
  # an init process as PID 1 forwards signals and reaps the haptic client's servo process;
  # the clients exit cleanly on SIGINT (the server also on SIGTERM)
  init: true
  stop_signal: SIGINT
  stop_grace_period: 10s
  healthcheck: &server-reachable
    test: ["CMD", "dve", "status", "--server", "172.28.0.10:3001", "--timeout", "2"]
    interval: 10s
    timeout: 5s
    retries: 3
    start_period: 20s

x-client: &client
  <<: *dve
  depends_on:
    server:
      condition: service_healthy

services:
  server:
    <<: *dve
    command: ["server", "--log-json"]
    environment:
      DVE_IFACE: 172.28.0.10
      DVE_TTL: "1"
      DVE_METRICS_PORT: "9300"
      DVE_SNAPSHOT_DIR: /var/lib/dve/snapshots
      # DVE_RESTORE=true docker compose up -d: start from the newest snapshot in the volume
      DVE_RESTORE: ${DVE_RESTORE:-false}
    ports:
      - "127.0.0.1:9300:9300"
    volumes:
      - snapshots:/var/lib/dve/snapshots
    restart: unless-stopped
    stop_signal: SIGTERM
    networks:
      dve:
        ipv4_address: 172.28.0.10

  client:
    <<: *client
    command: ["client", "--server", "172.28.0.10", "--iface", "0.0.0.0",
              "--bot", "wander", "--quiet", "--name", "bot"]

  tracker:
    <<: *client
    command: ["tracker", "--server", "172.28.0.10", "--iface", "0.0.0.0",
              "--source", "synthetic"]

  haptic:
    <<: *client
    command: ["haptic", "--server", "172.28.0.10", "--iface", "0.0.0.0", "--path", "push"]

  recorder:
    <<: *client
    command: ["record", "-o", "/var/lib/dve/sessions/session.dvr",
              "--server", "172.28.0.10:3001", "--iface", "0.0.0.0",
              "--rotate-seconds", "3600"]
    volumes:
      - sessions:/var/lib/dve/sessions
    # a restarted recorder would begin its files again under the same names: keep the
    # stopped one's files (`dve record --repair` re-indexes a file cut short)
    restart: "no"

  # How far one server goes on this Docker host: `dve loadtest` spawns its own server and
  # its bot clients inside this one container, on the container's loopback (the command
  # takes no interface flag, so its bots cannot reach the bridge address of `server`).
  loadtest:
    <<: *dve
    profiles: ["loadtest"]
    command: ["loadtest", "--spawn-server", "--clients", "200", "--entities", "10000",
              "--processes", "2", "--ramp", "20", "--duration", "60",
              "--out", "/var/lib/dve/loadtest", "--quiet"]
    volumes:
      - loadtest:/var/lib/dve/loadtest
    restart: "no"
    healthcheck:
      disable: true

networks:
  dve:
    driver: bridge
    ipam:
      config:
        - subnet: 172.28.0.0/24

volumes:
  snapshots:
  sessions:
  loadtest:
