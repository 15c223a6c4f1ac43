# Headless labd on the simulated plant. The install is the README's set-up (scripts/setup,
# which scripts/serve runs): the locked requirements/headless.txt, with its hashes, and labd on
# top with --no-deps, so the image and a fresh clone install the same packages; the image
# leaves out the 3D view's viser (it runs --no-viz) and the test tools. .dockerignore keeps
# the host's .venv and data/ out of the context. tests/packaging/test_docker.py replays this
# file's steps; scripts/build-image builds it for real with podman on a Debian base made
# locally (BASE is any image with bash, python3 >= 3.11 and its venv module).
ARG BASE=python:3.11-slim-bookworm
FROM ${BASE}
WORKDIR /opt/labd
COPY . .
# A build behind a TLS-inspecting proxy passes its CA bundle (a path mounted for the build
# only, as scripts/build-image does): pip trusts it while installing, the image keeps nothing.
ARG PIP_CERT
# pip's cache goes to a build cache mount (BuildKit keeps it for the next build), not the image.
RUN --mount=type=cache,target=/root/.cache/pip ./scripts/setup
# The context has no .git: the commit the image was built from comes as an argument
# (scripts/build-image passes it), so that status and run records name the build.
ARG LABD_COMMIT=unknown
ENV LABD_COMMIT=${LABD_COMMIT}
ENV LABD_DATA_DIR=/var/lib/labd
# Run records outlive the container: docker run -v labd-data:/var/lib/labd ...
VOLUME /var/lib/labd
# 8000: the API and dashboard; 8001: the control process's own e-stop port (POST /api/estop).
EXPOSE 8000 8001
# Binding beyond loopback needs a token: docker run -e LABD_TOKEN=... -p 8000:8000 -p 8001:8001 labd
# The loop asks for SCHED_FIFO and locked memory; give it --cap-add SYS_NICE --cap-add IPC_LOCK
# (without them it runs at normal priority and says so in /api/status).
# The 3D view binds loopback only (viser has no authentication), so it is off here.
CMD [".venv/bin/labd", "serve", "--profile", "sim", "--host", "0.0.0.0", "--no-viz", \
     "--estop-port", "8001"]
