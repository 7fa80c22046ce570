"""Structured log lines: ``event key=value ...`` for people, one JSON object with --log-json.

Callers log an event name plus fields (``log.info("client_joined", site=2)``) so a log
shipper can index them; :class:`RateLimitedLog` keeps a flood of bad input from flooding
the log too (the counters in the metrics still see every datagram).
"""

from __future__ import annotations

import json
import logging
import sys
import time
from typing import Any

LOGGER_NAME = "dve.server"


class _Formatter(logging.Formatter):
    def __init__(self, as_json: bool) -> None:
        super().__init__()
        self.as_json = as_json

    def format(self, record: logging.LogRecord) -> str:
        fields: dict[str, Any] = getattr(record, "fields", {})
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
        stamp += f".{int(record.msecs):03d}Z"
        if self.as_json:
            return json.dumps(
                {"ts": stamp, "level": record.levelname.lower(), "event": record.getMessage(),
                 **fields},
                default=str,
            )
        parts = " ".join(f"{k}={v}" for k, v in fields.items())
        return f"{stamp} {record.levelname.lower():7s} {record.getMessage()} {parts}".rstrip()


class EventLog:
    """A thin wrapper that turns keyword arguments into the record's fields."""

    def __init__(self, logger: logging.Logger) -> None:
        self.logger = logger

    def _log(self, level: int, event: str, fields: dict[str, Any]) -> None:
        if self.logger.isEnabledFor(level):
            self.logger.log(level, event, extra={"fields": fields})

    def info(self, event: str, **fields: Any) -> None:
        self._log(logging.INFO, event, fields)

    def warning(self, event: str, **fields: Any) -> None:
        self._log(logging.WARNING, event, fields)

    def error(self, event: str, **fields: Any) -> None:
        self._log(logging.ERROR, event, fields)

    def set_level(self, level: str) -> None:
        self.logger.setLevel(level.upper())


def configure(as_json: bool, level: str, name: str = LOGGER_NAME) -> EventLog:
    """Log ``name``'s lines to stderr in the chosen format (replacing earlier handlers of
    ours); the clients use it too, for their own logger."""
    logger = logging.getLogger(name)
    logger.handlers.clear()
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_Formatter(as_json))
    logger.addHandler(handler)
    logger.propagate = False
    logger.setLevel(level.upper())
    return EventLog(logger)


class RateLimitedLog:
    """At most one warning per key per ``interval`` seconds, with the count suppressed."""

    def __init__(self, log: EventLog, interval: float = 5.0) -> None:
        self.log = log
        self.interval = interval
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def warning(self, key: str, now: float, **fields: Any) -> None:
        last = self._last.get(key)
        if last is not None and now - last < self.interval:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return
        self._last[key] = now
        suppressed = self._suppressed.pop(key, 0)
        self.log.warning(key, suppressed=suppressed, **fields)
