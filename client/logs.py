"""The client library's structured log lines (logger ``dve.client``) in the server's format.

The library only logs (``multicast_fallback`` and the like); the ``dve`` client commands
send those lines to stderr as ``event key=value ...``, the format of dve.protocol.logs.
"""

from __future__ import annotations

import logging

from dve.protocol.logs import configure

LOGGER_NAME = "dve.client"


def client_logger() -> logging.Logger:
    return logging.getLogger(LOGGER_NAME)


def log_to_stderr(level: str = "info", as_json: bool = False) -> None:
    """Send the client's log lines to stderr (replacing earlier handlers of ours)."""
    configure(as_json, level, LOGGER_NAME)
