"""``dve server``'s first second: settings, logging, and the listening ports, nothing slow.

The ports are bound before the world, the physics and the metrics stack are even imported
(:mod:`dve.server.daemon` pulls them in), so a port that another process holds fails the
start within a second of typing the command, naming the port and the flag that moves it.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping
from typing import Any

from dve.protocol.logs import configure
from dve.server.config import ConfigError, load_settings
from dve.server.listening import ListeningSockets, PortUnavailable

EXIT_OK, EXIT_FAILURE, EXIT_CONFIG = 0, 1, 2


def run(config_file: str | None, flags: Mapping[str, Any],
        environ: Mapping[str, str] | None = None) -> int:
    """Load settings, bind the ports, then run the server in the foreground; the exit code."""
    environ = os.environ if environ is None else environ
    try:
        settings = load_settings(config_file, environ, flags)
    except ConfigError as exc:
        print(f"dve server: configuration error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    log = configure(settings.log_json, settings.log_level)
    try:
        sockets = ListeningSockets.bind(settings.iface, settings.control_port,
                                        settings.snapshot_port, settings.metrics_port)
    except PortUnavailable as exc:
        log.error("cannot_start", error=str(exc))
        return EXIT_FAILURE
    from dve.server.daemon import (
        run_bound,  # the world, physics and metrics: only once the ports are ours
    )

    return run_bound(settings, log, sockets,
                     lambda: load_settings(config_file, os.environ, flags))
