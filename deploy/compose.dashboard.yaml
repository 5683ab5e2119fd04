# The live dashboard, on top of compose.yaml: Rerun's web viewer, and the monitor streaming to it.
# Both run the full image (the runtime image has no Rerun):
#   docker compose -f deploy/compose.yaml -f deploy/compose.dashboard.yaml up --build
# then open http://localhost:9090/?url=rerun+http://localhost:9876/proxy
#
#   DAT_FULL_IMAGE   the full image                    (dat-runtime:full, ../Dockerfile --target full)
#   DAT_WEB_PORT     the web viewer's port, published on this host                        (9090)
#   DAT_GRPC_PORT    the viewer's gRPC port; the browser connects to it as well           (9876)

x-full: &full
  image: ${DAT_FULL_IMAGE:-dat-runtime:full}
  build:
    context: ..
    dockerfile: Dockerfile
    target: full

services:
  monitor:
    <<: *full
    environment:
      DAT_RERUN: connect rerun+http://viewer:9876/proxy

  viewer:
    <<: *full
    # Rerun's web viewer and its gRPC proxy (the rerun binary ships in the full image); no usage
    # data is sent (analytics disabled first).  rerun ignores SIGTERM as PID 1, so the shell stays
    # PID 1 and passes SIGTERM on (`docker compose stop` then ends it at once).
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
    stop_grace_period: 20s
