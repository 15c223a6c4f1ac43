# Headless labd on the simulated plant. The install steps are the README's first command
# (scripts/serve), unchanged, so the image and a fresh clone set up the same way.
# (Not built here: the development machines have no Docker engine.)
FROM python:3.11-slim
WORKDIR /opt/labd
COPY . .
RUN python3 -m venv .venv \
 && .venv/bin/python -m pip install --quiet --upgrade pip \
 && .venv/bin/python -m pip install --quiet -e .
CMD ["./scripts/serve"]
