"""Exception classes of the thin-client library."""

from __future__ import annotations


class ClientError(Exception):
    """Base class: something the client cannot do or recover from by itself."""


class ServerTimeout(ClientError):
    """No server answered in time; the message names the address that was tried."""

    def __init__(self, what: str, address: tuple[str, int], seconds: float) -> None:
        super().__init__(f"no {what} from {address[0]}:{address[1]} within {seconds:g} s")
        self.address = address
        self.seconds = seconds


class SnapshotError(ClientError):
    """The late-join snapshot stream was malformed, cut short or refused."""


class GroupPlanError(ClientError):
    """The server's group plan cannot be mapped onto interest management's group pool."""


class PatrolFileError(ClientError):
    """A patrol route file that cannot be read or holds no waypoints."""


class MulticastUnavailable(ClientError):
    """Multicast was required (``multicast = "on"``) and a group could not be joined."""
