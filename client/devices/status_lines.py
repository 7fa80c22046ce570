"""What ``dve tracker`` and ``dve haptic`` print while they run.

A person who starts one sees that it joined (the server and the avatar the device drives),
then a status line every few seconds that says it is still publishing (``--quiet`` drops
those), then the summary line, whether it ended by ``--duration`` or by Ctrl-C.
"""

from __future__ import annotations

from collections.abc import Callable

from dve.client.client import Client

#: Seconds between two status lines.
STATUS_INTERVAL_S = 5.0


def joined_line(client: Client, what: str) -> str:
    """``joined SERVER as avatar S:A:E (WHAT)``: where this command's PDUs go."""
    config, welcome = client.config, client.welcome
    avatar = welcome.avatar if welcome is not None else None
    who = f"avatar {avatar.site}:{avatar.application}:{avatar.entity}" if avatar else "no avatar"
    return f"joined {config.server_host}:{config.control_port} as {who} ({what})"


class StatusLines:
    """Calls ``out`` with a fresh status line every ``interval`` s of ``clock``, or never
    when ``quiet``."""

    def __init__(self, out: Callable[[str], None], clock: Callable[[], float],
                 quiet: bool = False, interval: float = STATUS_INTERVAL_S) -> None:
        self.out = out
        self.clock = clock
        self.quiet = quiet
        self.interval = interval
        self.next = clock() + interval

    def tick(self, line: Callable[[], str]) -> None:
        """Print ``line()`` when one is due (``line`` is only called then)."""
        if self.quiet:
            return
        now = self.clock()
        if now >= self.next:
            self.out(line())
            self.next = now + self.interval
