# dat-runtime: one image for the agent, the monitor and the router (deploy/README.md).
#
#   docker build -t dat-runtime .
#   docker run --rm dat-runtime router --listen tcp/0.0.0.0:7447
#
# BASE_IMAGE: any Debian-based image with python3 (3.11 or newer) and its venv module.  CI builds
# this file offline on a base made with debootstrap (tests/test_image.py).  A local wheelhouse
# can stand in for the package index: put the wheels in .wheelhouse/ and build with
# --build-arg PIP_NO_INDEX=1 --build-arg PIP_FIND_LINKS=/src/.wheelhouse.
ARG BASE_IMAGE=python:3.11-slim-bookworm

FROM ${BASE_IMAGE} AS build
# pip reads these from the environment; build arguments that are not given stay unset
ARG PIP_INDEX_URL
ARG PIP_FIND_LINKS
ARG PIP_NO_INDEX
WORKDIR /src
COPY . /src
RUN python3 -m venv /opt/dat \
    && /opt/dat/bin/pip install --no-cache-dir --disable-pip-version-check /src \
    && /opt/dat/bin/dat-runtime --version

FROM ${BASE_IMAGE}
# a non-root user; /results is where the deploy/ files put the monitor's results
RUN useradd --system --uid 10001 --user-group --create-home --home-dir /home/dat dat \
    && install -d -o 10001 -g 10001 /results
COPY --from=build /opt/dat /opt/dat
# every agent, monitor or router started in the container writes its heartbeat here, from its
# main loop; `dat-runtime health` fails once the file is older than the process promised
ENV PATH=/opt/dat/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    DAT_HEARTBEAT=/tmp/dat-heartbeat.json
USER 10001:10001
WORKDIR /home/dat
HEALTHCHECK --interval=10s --timeout=5s --start-period=20s --retries=3 \
    CMD ["dat-runtime", "health"]
# dat-runtime is PID 1: it installs its own SIGTERM/SIGINT handlers, so `docker stop` ends it
# cleanly (Zenoh session closed, the monitor's results written)
ENTRYPOINT ["dat-runtime"]
CMD ["--help"]
