"""The server's settings: one typed object built from defaults < TOML file < DVE_* env < flags.

Every layer is validated the same way, and every problem names where the value came from
(``dve.toml: tick_hz``, ``DVE_TICK_HZ``, ``--tick-hz``), so an operator can fix it without
reading this code. SIGHUP re-reads the file and environment but only applies the fields in
:data:`RELOADABLE` (sockets and the world cannot change under running clients).
"""

from __future__ import annotations

import dataclasses
import ipaddress
import os
import tomllib
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dve.protocol.extension import DEFAULT_ROOM_POOL
from dve.server.group_keys import GROUP_KEY_LEAD_S

ENV_PREFIX = "DVE_"


class ConfigError(ValueError):
    """A setting is unknown, of the wrong type or out of range; the message names its source."""


@dataclass(frozen=True)
class ServerSettings:
    """Everything ``dve server`` can be told. Field names are the TOML keys."""

    world: str | None = None  # world file; None = the embedded default world
    tick_hz: float = 60.0
    exercise: int = 1
    site: int = 1  # the server's own DIS site and application ids
    application: int = 1
    iface: str = "127.0.0.1"  # multicast interface and the address the server binds
    ttl: int = 0
    group_base: str = "239.255.0.1"  # the session group
    port: int = 3000  # multicast port (session and cell groups)
    control_port: int = 3001
    snapshot_port: int = 3002
    metrics_port: int = 9300  # 0 = no metrics endpoint
    cell_size: float = 25.0
    grid_pool: str = "239.255.1.0/24"
    room_pool: str = DEFAULT_ROOM_POOL  # travels to clients in the Welcome's group plan
    max_clients: int = 256  # Joins beyond this are refused (server_full)
    #: Sessions welcomed but silent since (no authenticated datagram) end after this many
    #: seconds; at most max_pending exist, a new Join ends the oldest (docs/SECURITY.md).
    pending_timeout: float = 3.0
    max_pending: int = 256
    heartbeat_interval: float = 1.0
    timeout: float = 12.0
    recovery_window: int = 4096
    #: Bytes/s of Nack answers per session (one second of burst) and for all sessions
    #: together: a few hundred lost events (~100 B each) come back at once, a bigger gap
    #: is answered with Gone (re-sync from the snapshot), a Nack flood cannot amplify.
    recovery_bytes_per_s: float = 256_000.0
    recovery_total_bytes_per_s: float = 4_000_000.0
    max_owned_per_session: int = 16  # objects one client may own at once
    max_inbound_per_tick: int = 1024
    max_datagram: int = 8192
    max_collision_events: int = 64  # Collision PDUs per tick; the rest are counted
    max_avatar_speed: float = 6.0
    #: "numpy" (the reference: bit-reproducible, replays agree), "opencl" (the kernels on a
    #: device; numpy with one warning where none can run them) or "auto" (whichever ran a
    #: few steps of the loaded world faster at start-up).
    physics_backend: str = "numpy"
    dr_position_threshold: float = 1.0  # m (DIS default)
    dr_orientation_threshold: float = 3.0  # degrees (DIS default)
    dr_heartbeat: float = 5.0  # s between Entity State updates of an unchanged entity
    dr_adaptive: bool = True  # shadow-model choice of DR algorithm (5x the publisher's cost)
    rate_pdus: float = 600.0  # per client, per second
    rate_bytes: float = 512_000.0
    secret: str | None = None
    #: Seconds between multicast group-key rotations (with a secret; docs/SECURITY.md).
    group_key_rotation: float = 600.0
    snapshot_dir: str | None = None
    snapshot_interval: float = 30.0
    snapshot_keep: int = 3
    restore: bool = False
    pidfile: str | None = None
    log_json: bool = False
    log_level: str = "info"

    def __post_init__(self) -> None:
        _validate(self)

    @property
    def tick_period(self) -> float:
        return 1.0 / self.tick_hz


#: Settings SIGHUP may change on a running server.
RELOADABLE = frozenset(
    {
        "log_level",
        "timeout",
        "max_avatar_speed",
        "rate_pdus",
        "rate_bytes",
        "max_inbound_per_tick",
        "max_collision_events",
        "max_clients",
        "pending_timeout",
        "max_pending",
        "snapshot_interval",
    }
)

_LOG_LEVELS = ("debug", "info", "warning", "error")
PHYSICS_BACKENDS = ("numpy", "opencl", "auto")
#: Settings that take one of a few words; checked per layer too, so the error names the
#: file, variable or flag that holds the bad word.
_CHOICES = {"log_level": _LOG_LEVELS, "physics_backend": PHYSICS_BACKENDS}


def _check(ok: bool, name: str, problem: str) -> None:
    if not ok:
        raise ConfigError(f"{name}: {problem}")


def _check_choice(name: str, value: Any, choices: tuple[str, ...], where: str) -> None:
    _check(value in choices, where, f"must be one of {', '.join(choices)}, got {value!r}")


def _validate(s: ServerSettings) -> None:
    _check(0 < s.tick_hz <= 1000, "tick_hz", f"must be in (0, 1000], got {s.tick_hz}")
    _check(0 <= s.exercise <= 255, "exercise", f"must be 0..255, got {s.exercise}")
    for name in ("site", "application"):
        value = getattr(s, name)
        _check(1 <= value <= 65534, name, f"must be 1..65534, got {value}")
    for name in ("port", "control_port", "snapshot_port", "metrics_port"):
        value = getattr(s, name)
        _check(0 <= value <= 65535, name, f"must be 0..65535, got {value}")
    _check(0 <= s.ttl <= 255, "ttl", f"must be 0..255, got {s.ttl}")
    try:
        iface = ipaddress.IPv4Address(s.iface)
    except ValueError as exc:
        raise ConfigError(f"iface: {s.iface!r} is not an IPv4 address") from exc
    _check(not iface.is_multicast, "iface", f"{s.iface} is a multicast address")
    scope = ipaddress.IPv4Network("239.255.0.0/16")
    try:
        group = ipaddress.IPv4Address(s.group_base)
    except ValueError as exc:
        raise ConfigError(f"group_base: {s.group_base!r} is not an IPv4 address") from exc
    _check(group in scope, "group_base", f"{s.group_base} is not inside {scope}")
    for name in ("grid_pool", "room_pool"):
        try:
            net = ipaddress.IPv4Network(getattr(s, name))
        except ValueError as exc:
            raise ConfigError(f"{name}: {exc}") from exc
        _check(net.subnet_of(scope), name, f"{net} is not inside {scope}")
        _check(group not in net, name, f"{net} contains the session group {group}")
    for name in ("cell_size", "heartbeat_interval", "timeout", "max_avatar_speed",
                 "dr_position_threshold", "dr_orientation_threshold", "dr_heartbeat",
                 "rate_pdus", "rate_bytes", "snapshot_interval", "recovery_bytes_per_s",
                 "pending_timeout",
                 "recovery_total_bytes_per_s"):
        value = getattr(s, name)
        _check(value > 0, name, f"must be positive, got {value}")
    _check(s.timeout > s.heartbeat_interval, "timeout",
           f"must exceed heartbeat_interval {s.heartbeat_interval}, got {s.timeout}")
    for name in ("recovery_window", "max_inbound_per_tick", "snapshot_keep", "max_clients",
                 "max_owned_per_session", "max_pending"):
        value = getattr(s, name)
        _check(value >= 1, name, f"must be at least 1, got {value}")
    _check(s.max_collision_events >= 0, "max_collision_events", "must not be negative")
    _check(64 <= s.max_datagram <= 65507, "max_datagram",
           f"must be 64..65507, got {s.max_datagram}")
    for name, choices in _CHOICES.items():
        _check_choice(name, getattr(s, name), choices, name)
    _check(not s.restore or s.snapshot_dir is not None, "restore", "needs snapshot_dir")
    _check(s.secret is None or len(s.secret) >= 8, "secret", "must be at least 8 characters")
    _check(s.group_key_rotation > GROUP_KEY_LEAD_S, "group_key_rotation",
           f"must exceed the {GROUP_KEY_LEAD_S} s announcement lead, got {s.group_key_rotation}")


_TYPES: dict[str, Any] = typing.get_type_hints(ServerSettings)


def _coerce(name: str, value: Any, source: str) -> Any:
    """A value of the field's type from TOML data or an environment string."""
    hint = _TYPES[name]
    optional = hint != (base := _base_type(hint))
    where = f"{source}: {name}"
    if isinstance(value, str) and base is not str:
        text = value.strip()
        if optional and text.lower() in ("", "none"):
            return None
        try:
            if base is bool:
                lowered = text.lower()
                if lowered not in ("1", "0", "true", "false", "yes", "no", "on", "off"):
                    raise ValueError(text)
                return lowered in ("1", "true", "yes", "on")
            return base(text)
        except ValueError as exc:
            raise ConfigError(f"{where}: expected {base.__name__}, got {value!r}") from exc
    if value is None and optional:
        return None
    if base is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if not isinstance(value, base) or (base is not bool and isinstance(value, bool)):
        raise ConfigError(f"{where}: expected {base.__name__}, got {value!r}")
    return value


def _base_type(hint: Any) -> type:
    args = getattr(hint, "__args__", None)
    if args:
        return next(a for a in args if a is not type(None))
    return hint


def _layer(values: Mapping[str, Any], source: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, value in values.items():
        if name not in _TYPES:
            raise ConfigError(f"{source}: unknown setting {name!r}")
        out[name] = _coerce(name, value, source)
        if name in _CHOICES:
            _check_choice(name, out[name], _CHOICES[name], f"{source}: {name}")
    return out


def read_toml(path: str | Path) -> dict[str, Any]:
    """The settings in a TOML file (top level or a ``[server]`` table)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from exc
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: {exc}") from exc
    table = data.get("server", data)
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: [server] must be a table")
    return _layer(table, str(path))


def read_env(environ: Mapping[str, str]) -> dict[str, Any]:
    """``DVE_TICK_HZ=30`` style variables; other DVE_* names are refused (typos)."""
    values: dict[str, Any] = {}
    for key, value in environ.items():
        if not key.startswith(ENV_PREFIX) or key == "DVE_CONFIG":
            continue
        name = key[len(ENV_PREFIX):].lower()
        if name not in _TYPES:
            raise ConfigError(f"{key}: unknown setting (no {name!r})")
        values.update(_layer({name: value}, key))
    return values


def load_settings(
    config_file: str | Path | None = None,
    environ: Mapping[str, str] | None = None,
    flags: Mapping[str, Any] | None = None,
) -> ServerSettings:
    """Merge the layers; ``flags`` holds only the options given on the command line."""
    environ = os.environ if environ is None else environ
    config_file = config_file or environ.get("DVE_CONFIG")
    merged: dict[str, Any] = {}
    if config_file:
        merged.update(read_toml(config_file))
    merged.update(read_env(environ))
    merged.update(_layer(flags or {}, "command line"))
    return ServerSettings(**merged)


def reloaded(current: ServerSettings, fresh: ServerSettings) -> tuple[ServerSettings, list[str]]:
    """``current`` with the reloadable fields of ``fresh``; also the names that changed."""
    changed = [n for n in sorted(RELOADABLE) if getattr(current, n) != getattr(fresh, n)]
    return dataclasses.replace(current, **{n: getattr(fresh, n) for n in changed}), changed
