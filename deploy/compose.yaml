# dat-runtime on one host: a Zenoh router, the paper example's 4 agents, the monitor and Rerun's
# web viewer.  `docker compose -f deploy/compose.yaml up --build`, then open
#   http://localhost:9090/?url=rerun+http://localhost:9876/proxy
# Across machines: deploy/README.md (the same file, with DAT_ROUTER_HOST on the agents' hosts).
#
# Variables (environment or an .env file beside this file):
#   DAT_IMAGE        image name                       (dat-runtime:latest, built from ../Dockerfile)
#   DAT_ROUTER_HOST  where agents and monitor find the router (router: the service on this host)
#   DAT_ROUTER_PORT  the router's port, published on this host                            (7447)
#   DAT_RUN_SET      config overrides for every process: one, or a JSON list   (run.steps=2000)
#                    e.g. DAT_RUN_SET='["run.steps=5000", "run.seed=3"]'
#   DAT_WEB_PORT     the web viewer's port, published on this host                        (9090)
#   DAT_GRPC_PORT    the viewer's gRPC port; the browser connects to it as well           (9876)
# Every process must use the same config: the embedded paper example plus DAT_RUN_SET.

name: dat-runtime

x-dat: &dat
  image: ${DAT_IMAGE:-dat-runtime:latest}
  build:
    context: ..
    dockerfile: Dockerfile
  restart: "no"
  stop_grace_period: 20s

x-client-env: &client-env
  DAT_ZENOH_MODE: client
  DAT_CONNECT: tcp/${DAT_ROUTER_HOST:-router}:${DAT_ROUTER_PORT:-7447}
  DAT_SET: ${DAT_RUN_SET:-run.steps=2000}

x-agent-env: &agent-env
  <<: *client-env
  DAT_EXPECT_MONITOR: "true"  # start once the monitor listens: it records every step

x-agent: &agent
  <<: *dat
  command: ["agent"]
  # an agent publishes nothing on this host: its dashboard and results are the monitor's

services:
  router:
    <<: *dat
    command: ["router"]
    environment:
      DAT_LISTEN: tcp/0.0.0.0:7447
    ports:
      - "${DAT_ROUTER_PORT:-7447}:7447"
    restart: unless-stopped

  agent-0:
    <<: *agent
    environment:
      <<: *agent-env
      DAT_ID: "0"
  agent-1:
    <<: *agent
    environment:
      <<: *agent-env
      DAT_ID: "1"
  agent-2:
    <<: *agent
    environment:
      <<: *agent-env
      DAT_ID: "2"
  agent-3:
    <<: *agent
    environment:
      <<: *agent-env
      DAT_ID: "3"

  monitor:
    <<: *dat
    command: ["monitor"]
    environment:
      <<: *client-env
      DAT_OUT: /results/run
      DAT_OVERWRITE: "true"
      DAT_RERUN: connect rerun+http://viewer:9876/proxy
    volumes:
      - results:/results

  viewer:
    <<: *dat
    # Rerun's web viewer and its gRPC proxy, from the same image (the rerun binary ships in it);
    # no usage data is sent (analytics disabled first).  rerun ignores SIGTERM as PID 1, so the
    # shell stays PID 1 and passes SIGTERM on (`docker compose stop` then ends it at once).
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        rerun analytics disable >/dev/null || exit 1;
        rerun --serve-web --bind 0.0.0.0 --web-viewer-port 9090 --port 9876 &
        trap 'kill $$!' TERM INT; wait $$!
    ports:
      - "${DAT_WEB_PORT:-9090}:9090"
      - "${DAT_GRPC_PORT:-9876}:9876"
    healthcheck:
      disable: true  # no heartbeat: it is not a dat-runtime process
    restart: unless-stopped

volumes:
  results:
