# Headless labd on the simulated plant. The install steps are the README's first command
# (scripts/serve), unchanged, so the image and a fresh clone set up the same way; the
# container then starts the daemon itself, as the script's last line does.
# (Not built here: the development machines have no Docker engine.)
FROM python:3.11-slim
WORKDIR /opt/labd
COPY . .
RUN python3 -m venv .venv \
 && .venv/bin/python -m pip install --quiet --upgrade pip \
 && .venv/bin/python -m pip install --quiet -e .
EXPOSE 8000
# Binding beyond loopback needs a token: docker run -e LABD_TOKEN=... -p 8000:8000 labd
# The loop asks for SCHED_FIFO and locked memory; give it --cap-add SYS_NICE --cap-add IPC_LOCK
# (without them it runs at normal priority and says so in /api/status).
# The 3D view binds loopback only (viser has no authentication), so it is off here.
CMD [".venv/bin/labd", "serve", "--host", "0.0.0.0", "--no-viz"]
