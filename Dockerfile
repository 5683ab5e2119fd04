# dat-runtime images (deploy/README.md).  Two targets from one file:
#
#   runtime (the default, the last stage): the agent, the monitor and the router, `security init`
#           and `health`; the package's base dependencies only (no simulator, no dashboard)
#   full    everything (`pip install '.[full]'`): also `simulate`, `plot`, `--rerun` and Rerun's
#           web viewer (deploy/compose.dashboard.yaml runs the viewer and the monitor from it)
#
#   docker build -t dat-runtime:runtime .
#   docker build --target full -t dat-runtime:full .
#   docker run --rm dat-runtime:runtime router --listen tcp/0.0.0.0:7447
#
# BASE_IMAGE: any Debian-based image with python3 (3.11 or newer) and its venv module.  CI builds
# this file offline on a base made with debootstrap (tests/containers.py).  A local wheelhouse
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

# the runtime's environment, trimmed: pip and setuptools go (nothing is installed at run
# time), and so do the
# parts of pyarrow that nothing here loads (Flight, the S3/GCS/Azure/HDFS filesystems, ORC, the
# C++ headers, the test suites); `import pyarrow.parquet` needs the rest
FROM build AS build-runtime
# hadolint ignore=DL3003
RUN /opt/dat/bin/python -m pip uninstall --yes --quiet setuptools pip \
    && cd /opt/dat/lib/python3*/site-packages \
    && rm -rf pyarrow/include pyarrow/tests pyarrow/src numpy/*/tests numpy/tests \
        pyarrow/libarrow_flight.so* pyarrow/_flight.* pyarrow/flight.py \
        pyarrow/libarrow_s3.so* pyarrow/_s3fs.* pyarrow/_gcsfs.* pyarrow/_azurefs.* \
        pyarrow/libarrow_gcs.so* pyarrow/libarrow_azure.so* \
        pyarrow/_hdfs.* pyarrow/_orc.* pyarrow/orc.py \
        pyarrow/libarrow_python.so pyarrow/libarrow_python.so.*.*.* \
        pyarrow/libarrow_python_flight.so* pyarrow/libarrow_python_parquet_encryption.so.*.*.* \
        pyarrow/libarrow_python_parquet_encryption.so pyarrow/_pyarrow_cpp_tests.* \
    && /opt/dat/bin/python -c "import pyarrow.parquet, zenoh, dat_runtime.cli"

FROM build AS build-full
# build arguments are per stage: the package source again
ARG PIP_INDEX_URL
ARG PIP_FIND_LINKS
ARG PIP_NO_INDEX
RUN /opt/dat/bin/pip install --no-cache-dir --disable-pip-version-check '/src[full]' \
    && /opt/dat/bin/dat-runtime --version

# what both images share: a non-root user; /results is where the deploy/ files put the results
FROM ${BASE_IMAGE} AS image
RUN useradd --system --uid 10001 --user-group --create-home --home-dir /home/dat dat \
    && install -d -o 10001 -g 10001 /results
# every agent, monitor or router started in the container writes its heartbeat here, from its
# main loop; `dat-runtime health` fails once the file is older than the process promised (that
# promise detects a stuck loop; the check's own timeout only bounds a slow start of the check
# command on a busy host)
ENV PATH=/opt/dat/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    DAT_HEARTBEAT=/tmp/dat-heartbeat.json
USER 10001:10001
WORKDIR /home/dat
HEALTHCHECK --interval=10s --timeout=10s --start-period=30s --retries=3 \
    CMD ["python3", "-m", "dat_runtime.runtime.health"]
# dat-runtime is PID 1: it installs its own SIGTERM/SIGINT handlers, so `docker stop` ends it
# cleanly (Zenoh session closed, the monitor's results written)
ENTRYPOINT ["dat-runtime"]
CMD ["--help"]

FROM image AS full
COPY --from=build-full /opt/dat /opt/dat

FROM image AS runtime
COPY --from=build-runtime /opt/dat /opt/dat
