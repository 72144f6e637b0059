# relay: fan-out of Axis Neuron calculation-data streams.
#
#   docker build -t relay .
#   docker run --rm -p 127.0.0.1:7300:7300 -p 127.0.0.1:7303:7303 relay
#   docker run --rm -v "$PWD/my-relay.toml:/etc/relay/relay.toml:ro" -p 7300:7300 relay
#
# The relay is PID 1 (exec-form ENTRYPOINT): `docker stop` sends it SIGTERM and it shuts
# down in order within its grace period (config: [shutdown] grace_period, 8 s here,
# below docker's default 10 s stop timeout).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /src
COPY pyproject.toml setup.py README.md ./
COPY relay ./relay
# gcc builds relay._fanout (the hub's C fan-out, setup.py) and leaves with the build.
RUN apt-get update \
    && apt-get install -y --no-install-recommends gcc libc6-dev \
    && pip install . \
    && python -c "import relay.fanout as f; assert f.MODE == 'C', f.MODE" \
    && apt-get purge -y --auto-remove gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/* /src

# The default configuration binds 0.0.0.0 inside the container (stated in the file);
# mount your own at /etc/relay/relay.toml.
COPY config/docker.toml /etc/relay/relay.toml

RUN useradd --system --uid 10001 --no-create-home --shell /usr/sbin/nologin relay
USER relay
WORKDIR /home/relay

# 7300: WebSocket + HTTP (dashboard, /healthz, /metrics); 7303: Axis Neuron-compatible
# binary Calc port; 7304: negotiated TCP.
EXPOSE 7300 7303 7304

HEALTHCHECK --interval=15s --timeout=3s --start-period=10s --retries=3 \
    CMD ["python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:7300/healthz', timeout=2)"]

STOPSIGNAL SIGTERM
ENTRYPOINT ["relay"]
CMD ["serve", "--config", "/etc/relay/relay.toml"]
