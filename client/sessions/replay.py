"""``dve replay``: a recorded session (``.dvr``) or a DIS capture (pcap/pcapng) happening again.

This module is the program's main; each of its jobs has its own module:

* :mod:`.replay_sources`: opening a ``.dvr`` or a capture (lenient reading, damaged chunks);
* :mod:`.replay_schedule`: :class:`Replayer`, the timing (speed, pause, seek, loop) and the
  sending;
* :mod:`.standin_server`: the stand-in server that answers Joins, late joins and Nacks;
* :mod:`.replay_keys`: the terminal's keys (through :mod:`dve.client.terminal_input`);
* :mod:`dve.client.realtime`: the scheduling priority ``--realtime`` asks for;
* :mod:`.replay_cli`: the options and the reading of the command line's arguments.
"""

from __future__ import annotations

import asyncio
import signal
from collections.abc import Callable

from dve.client.realtime import fifo_priority
from dve.client.sessions.replay_cli import ReplayOptions
from dve.client.sessions.replay_schedule import Replayer, ReplayStats
from dve.protocol.transport import new_event_loop

#: SCHED_FIFO priority of ``dve replay --realtime`` (below the haptic servo's 50).
REPLAY_PRIORITY = 10


def run_replay(source: str, options: ReplayOptions, out: Callable[[str], None] = print,
               realtime: bool = False) -> ReplayStats:
    """``dve replay``'s main."""
    if realtime:
        # sub-millisecond timing on a busy machine (the waits sleep; only the last 1.5 ms
        # before a send spins)
        fifo_priority(REPLAY_PRIORITY)

    async def main() -> ReplayStats:
        replayer = Replayer(source, options, out)
        for warning in replayer.stats.warnings:
            out(f"warning: {warning}")
        loop = asyncio.get_running_loop()
        for signum in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(signum, replayer.stop)
        return await replayer.run()

    with asyncio.Runner(loop_factory=new_event_loop) as runner:
        return runner.run(main())
