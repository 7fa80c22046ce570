# dve in a container: the package installed the README's way, `dve` as the entry point.
# docker-compose.yml runs the server and the clients from this one image.
FROM python:3.11-slim

# A non-root user owns the checkout, the virtual environment and the data folders
# (named volumes mounted there start with this ownership).
RUN useradd --create-home --uid 10001 dve \
    && mkdir -p /opt/dve /var/lib/dve/snapshots /var/lib/dve/sessions /var/lib/dve/loadtest \
    && chown -R dve:dve /opt/dve /var/lib/dve
USER dve
WORKDIR /opt/dve

COPY --chown=dve:dve pyproject.toml README.md ./
COPY --chown=dve:dve dve ./dve
COPY --chown=dve:dve protocol ./protocol
COPY --chown=dve:dve sim ./sim
COPY --chown=dve:dve interest_mgmt ./interest_mgmt
COPY --chown=dve:dve server ./server
COPY --chown=dve:dve client ./client
COPY --chown=dve:dve docs ./docs

RUN python3 -m venv .venv && .venv/bin/pip install -e '.[all]'

ENV PATH=/opt/dve/.venv/bin:$PATH \
    PYTHONUNBUFFERED=1

# session group (UDP), control (UDP), late-join snapshots (TCP), metrics, browser viewer
EXPOSE 3000/udp 3001/udp 3002/tcp 9300/tcp 8080/tcp

# The server answers `dve status` on its control port; compose points it at the server's
# address for every service, so a client container is healthy while it can reach the server.
HEALTHCHECK --interval=10s --timeout=5s --start-period=20s --retries=3 \
    CMD ["dve", "status", "--timeout", "2"]

ENTRYPOINT ["dve"]
CMD ["server"]
