# dat-runtime on one host: a Zenoh router, the paper example's 4 agents and the monitor, each in its
# own container, all from the runtime image.  `docker compose -f deploy/compose.yaml up --build`.
# The live dashboard (Rerun's web viewer, and the monitor streaming to it, from the full image):
#   docker compose -f deploy/compose.yaml -f deploy/compose.dashboard.yaml up --build
# then open http://localhost:9090/?url=rerun+http://localhost:9876/proxy
# Across machines: deploy/README.md (the same file, with DAT_ROUTER_HOST on the agents' hosts;
# deploy/compose.sites.yaml for two sites joined by the router).
#
# Variables (environment or an .env file beside this file):
#   DAT_IMAGE        the runtime image                (dat-runtime:runtime, ../Dockerfile's default)
#   DAT_ROUTER_HOST  where agents and monitor find the router (router: the service on this host)
#   DAT_ROUTER_PORT  the router's port, published on this host                            (7447)
#   DAT_ROUTER_LOG   the router's Zenoh log level (RUST_LOG)                               (error)
#   DAT_RUN_SET      config overrides for every process: one, or a JSON list   (run.steps=2000)
#                    e.g. DAT_RUN_SET='["run.steps=5000", "run.seed=3"]'
#   DAT_AGENT_RESTART  the agents' restart policy: "no", or on-failure with DAT_RUN_SET
#                    including runtime.clock='realtime' and runtime.start_at (an agent restarted
#                    after that time joins the run under way; deploy/README.md)
# Every process must use the same config: the embedded paper example plus DAT_RUN_SET.

name: dat-runtime

x-dat: &dat
  image: ${DAT_IMAGE:-dat-runtime:runtime}
  build:
    context: ..
    dockerfile: Dockerfile
    target: runtime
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
  restart: ${DAT_AGENT_RESTART:-no}
  # an agent publishes nothing on this host: its dashboard and results are the monitor's

services:
  router:
    <<: *dat
    command: ["router"]
    environment:
      DAT_LISTEN: tcp/0.0.0.0:${DAT_ROUTER_PORT:-7447}
      # Zenoh's own log: errors, such as a session closed because its queue stayed full
      RUST_LOG: ${DAT_ROUTER_LOG:-error}
    ports:
      - "${DAT_ROUTER_PORT:-7447}:${DAT_ROUTER_PORT:-7447}"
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
      DAT_RERUN: ${DAT_RERUN:-off}  # the dashboard override streams to its viewer
    volumes:
      - results:/results

volumes:
  results:
