# vfmav guidance service. Default: the built-in SITL demo on loopback, plots into ~/out.
#   docker build -t vfmav .
#   docker run --rm -v "$PWD/out:/home/vfmav/out" vfmav
# Against a real autopilot, see deploy/README.md. tests/test_packaging.py parses this file
# and runs its `pip install` step in a fresh venv: keep each install step a plain RUN line.
FROM python:3.12-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore \
    MPLBACKEND=Agg

# A dedicated non-root user; dialout gives access to a passed-through serial port.
RUN useradd --create-home --uid 1000 --shell /usr/sbin/nologin --groups dialout vfmav

# The checkout (.dockerignore keeps .venv, .git, out/ and caches out of the context).
WORKDIR /src
COPY . /src
RUN pip install --no-cache-dir ".[plot]"

# Missions, so the default command (and `-v`-less runs) find configs/*.yaml.
WORKDIR /home/vfmav
COPY configs/ /home/vfmav/configs/

USER vfmav
# On `docker stop` the service sends a stop setpoint, asks the autopilot for HOLD, exits 0.
STOPSIGNAL SIGTERM
ENTRYPOINT ["vfmav"]
CMD ["demo", "configs/paper_path_following.yaml", "--lockstep", "--out", "/home/vfmav/out"]
