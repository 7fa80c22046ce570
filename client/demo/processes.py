"""The demo's child processes: each part is started as ``python -m dve <command>``, exactly
as a user would start it, and stopped with a bounded signal ladder.

Every child gets its own process group, so a Ctrl-C in the terminal reaches only the demo,
which then stops the children in order (clients first, the server last) instead of all at
once. The ladder is SIGINT (the commands' clean exit), then SIGTERM, then SIGKILL of the
whole group (a haptic client's forked servo loop included).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

#: Seconds a child has after SIGINT, then after SIGTERM, before the next step.
INTERRUPT_WAIT_S = 15.0
TERMINATE_WAIT_S = 3.0
KILL_WAIT_S = 2.0
_POLL_S = 0.05
#: What click prints when Ctrl-C comes before a command's own handling is in place.
CLICK_ABORT_LINE = "Aborted!"


@dataclass
class ChildProcess:
    """One ``python -m dve`` child with its log file; ``outcome`` says how it ended."""

    name: str
    argv: list[str]
    log_path: Path
    #: Whether it joins the server as a client (the summary counts those).
    joins: bool = True
    process: subprocess.Popen[bytes] | None = None
    killed: bool = False
    interrupted: bool = False  # the ladder signalled it
    _log: IO[bytes] | None = field(default=None, repr=False)

    def start(self, environ: dict[str, str]) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = self.log_path.open("ab")
        self.process = subprocess.Popen([sys.executable, "-m", "dve", *self.argv],
                                        stdin=subprocess.DEVNULL, stdout=self._log,
                                        stderr=subprocess.STDOUT, env=environ,
                                        process_group=0)

    @property
    def pid(self) -> int | None:
        return self.process.pid if self.process is not None else None

    @property
    def returncode(self) -> int | None:
        return self.process.poll() if self.process is not None else None

    @property
    def running(self) -> bool:
        return self.process is not None and self.process.poll() is None

    @property
    def stopped_while_starting(self) -> bool:
        """Interrupted before its command was up: click's abort (exit 1, ``Aborted!``)."""
        return (self.interrupted and self.returncode == 1
                and self.log_tail(1) == CLICK_ABORT_LINE)

    @property
    def failed(self) -> bool:
        """Killed by the ladder, or ended with a non-zero code of its own."""
        code = self.returncode
        return self.killed or (code is not None and code != 0
                               and not self.stopped_while_starting)

    def outcome(self) -> str:
        if self.process is None:
            return "not started"
        code = self.returncode
        if code is None:
            return "running"
        if self.killed:
            return "killed (did not stop in time)"
        if self.stopped_while_starting:
            return "stopped while starting"
        if code < 0:
            return f"ended by {signal.Signals(-code).name}"
        return "ok" if code == 0 else f"exit {code}"

    def signal(self, signum: int) -> None:
        if self.running:
            assert self.process is not None
            self.interrupted = True
            with contextlib.suppress(ProcessLookupError):
                self.process.send_signal(signum)

    def kill_group(self) -> None:
        """SIGKILL the child's whole process group (it leads it)."""
        if self.process is None:
            return
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.process.pid, signal.SIGKILL)
        self.killed = self.killed or self.process.poll() is None

    def close_log(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None

    def log_tail(self, lines: int = 3) -> str:
        """The last lines of the child's log, for a failure message."""
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return " | ".join(text.strip().splitlines()[-lines:])


def _wait_all(children: Sequence[ChildProcess], seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while any(c.running for c in children) and time.monotonic() < deadline:
        time.sleep(_POLL_S)


def stop_children(children: Sequence[ChildProcess], interrupt_wait: float = INTERRUPT_WAIT_S,
                  terminate_wait: float = TERMINATE_WAIT_S) -> None:
    """SIGINT, then SIGTERM, then SIGKILL, each step bounded; a second Ctrl-C skips ahead."""
    try:
        for signum, wait in ((signal.SIGINT, interrupt_wait), (signal.SIGTERM, terminate_wait)):
            for child in children:
                child.signal(signum)
            _wait_all(children, wait)
            if not any(c.running for c in children):
                break
    except KeyboardInterrupt:
        pass
    for child in children:
        if child.running:
            child.kill_group()
    _wait_all(children, KILL_WAIT_S)
    for child in children:
        child.close_log()
