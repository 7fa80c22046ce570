"""Where a client finds its server and how it behaves; one frozen record shared by all parts."""

from __future__ import annotations

from dataclasses import dataclass

from dve.client.multicast_probe import DEFAULT_WINDOW
from dve.protocol.transport import DEFAULT_GROUP, DEFAULT_INTERFACE, DIS_PORT

#: ``auto``: multicast, and the server's unicast relay when multicast proves unavailable
#: (docs/SESSION_PROTOCOL.md, "Multicast or relay"); ``on``: multicast or fail; ``off``:
#: relay from the start.
MULTICAST_MODES = ("auto", "on", "off")


@dataclass(frozen=True)
class ClientConfig:
    """Defaults follow docs/SESSION_PROTOCOL.md (control port 3001, session group port 3000).

    ``view_radius`` is how far around the avatar (or the observer's focus) the client wants
    Entity State, in metres; it also serves as the aura for chat.
    """

    server_host: str = DEFAULT_INTERFACE
    control_port: int = 3001
    session_group: str = DEFAULT_GROUP
    session_port: int = DIS_PORT
    interface: str = DEFAULT_INTERFACE
    name: str = "client"
    wants_avatar: bool = False
    multicast: str = "auto"
    #: Seconds of silence on the joined groups (while traffic is due) that prove multicast
    #: unavailable in ``auto`` mode.
    multicast_probe: float = DEFAULT_WINDOW
    secret: bytes | None = None
    join_timeout: float = 3.0
    join_retry: float = 0.25
    snapshot_timeout: float = 10.0
    entity_timeout: float = 12.0
    blend_time: float = 0.25
    view_radius: float = 50.0
    margin_cells: float = 0.5
    #: After the server stopped the client re-sends Join until a server answers, never
    #: giving up; the wait between tries doubles from ``join_retry`` up to this.
    rejoin_backoff: float = 2.0
    #: The world file (for its building's room groups); None = the packaged default world.
    world: str | None = None
    #: Seconds between upkeep passes (heartbeat due?, Nack polls, memberships); a process
    #: running hundreds of clients (``dve loadtest``) slows it down to stay light.
    maintenance_interval: float = 0.02
    #: Time multicast arrivals by the kernel's receive stamps (one ioctl a datagram): what
    #: the load test's latency needs when one process holds hundreds of clients.
    kernel_stamps: bool = False

    def __post_init__(self) -> None:
        if self.multicast not in MULTICAST_MODES:
            raise ValueError(f"multicast must be one of {', '.join(MULTICAST_MODES)}, "
                             f"got {self.multicast!r}")

    @property
    def control_address(self) -> tuple[str, int]:
        return (self.server_host, self.control_port)
