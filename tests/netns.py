"""Private network namespaces for tests: real sockets, no traffic on the host's network.

A test gets a fresh namespace (``ip netns add dve-test-<random>``) holding only ``lo``,
brought up with multicast on and a ``224.0.0.0/4 dev lo`` route, so multicast to
239.255.x.x works and can reach nothing else.

Switching: :func:`entered` moves the *calling thread* into the namespace with
``setns(fd, CLONE_NEWNET)`` and moves it back afterwards through an fd of the thread's
own original namespace, kept open for the purpose. Only that thread switches; sockets
keep the namespace they were created in, and threads inherit the namespace of the
thread that starts them. pytest runs fixtures and the test body (including
pytest-asyncio's event loop) in one thread, so every socket a test opens is inside.

Subprocesses (a real server, say) run inside with :meth:`NetNamespace.popen` /
:meth:`NetNamespace.run`, i.e. ``ip netns exec NAME ...``, whichever namespace the
caller's thread is in.

Anything missing (not root, no ``ip``/``tc``, no namespace support, no netem) raises
``pytest.skip`` with the reason; the namespace is deleted whatever happens.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import secrets
import shutil
import subprocess
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import pytest

CLONE_NEWNET = 0x40000000
NAME_PREFIX = "dve-test-"
_COMMAND_TIMEOUT_S = 10.0


class NetnsUnavailable(RuntimeError):
    """This machine or user cannot create or enter network namespaces."""


def _run(argv: Sequence[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        list(argv), capture_output=True, text=True, timeout=_COMMAND_TIMEOUT_S, check=False
    )


def _checked(argv: Sequence[str]) -> None:
    result = _run(argv)
    if result.returncode != 0:
        detail = (result.stderr or result.stdout).strip()
        raise NetnsUnavailable(f"`{' '.join(argv)}` failed ({result.returncode}): {detail}")


def setns(fd: int, nstype: int = CLONE_NEWNET) -> None:
    """Move the calling thread into the namespace behind ``fd`` (os.setns from 3.12)."""
    if hasattr(os, "setns"):
        os.setns(fd, nstype)
        return
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.setns(ctypes.c_int(fd), ctypes.c_int(nstype)) != 0:
        errno = ctypes.get_errno()
        raise OSError(errno, f"setns: {os.strerror(errno)}")


def _own_netns_path() -> str:
    """The calling *thread's* namespace file; /proc/self is the main thread's."""
    path = "/proc/thread-self/ns/net"
    return path if os.path.exists(path) else "/proc/self/ns/net"


def unavailable_reason() -> str | None:
    """Why namespaces cannot be used here, or None if they probably can."""
    if not hasattr(os, "geteuid") or not os.path.exists("/proc/self/ns/net"):
        return "network namespaces need Linux"
    if os.geteuid() != 0:
        return "network namespace tests need root"
    if shutil.which("ip") is None:
        return "network namespace tests need iproute2's `ip`"
    return None


@dataclass(frozen=True)
class NetNamespace:
    """A named network namespace created by :func:`create_namespace`."""

    name: str

    @property
    def path(self) -> str:
        """The bind-mounted namespace file `ip netns add` makes."""
        return f"/run/netns/{self.name}"

    def exec_argv(self, argv: Sequence[str]) -> list[str]:
        """``argv`` prefixed to run inside this namespace."""
        return ["ip", "netns", "exec", self.name, *argv]

    def run(
        self, argv: Sequence[str], *, timeout: float = _COMMAND_TIMEOUT_S, **kwargs: Any
    ) -> subprocess.CompletedProcess[str]:
        """Run a command inside and wait (text output captured unless overridden)."""
        kwargs.setdefault("capture_output", True)
        kwargs.setdefault("text", True)
        kwargs.setdefault("check", False)
        return subprocess.run(self.exec_argv(argv), timeout=timeout, **kwargs)

    def popen(self, argv: Sequence[str], **kwargs: Any) -> subprocess.Popen[Any]:
        """Start a long-running command inside (a server); the caller stops it."""
        return subprocess.Popen(self.exec_argv(argv), **kwargs)

    def set_loss(self, percent: float) -> None:
        """Drop ``percent`` % of packets on the namespace's ``lo`` (tc netem); skip if no netem.

        Uses ``tc qdisc replace``, which adds the qdisc the first time and changes the
        loss on later calls.
        """
        if not 0.0 <= percent <= 100.0:
            raise ValueError(f"loss {percent}% outside 0..100")
        if shutil.which("tc") is None:
            pytest.skip("packet-loss tests need iproute2's `tc`")
        argv = ["tc", "qdisc", "replace", "dev", "lo", "root", "netem", "loss", f"{percent}%"]
        result = self.run(argv)
        if result.returncode != 0:
            detail = (result.stderr or result.stdout).strip()
            pytest.skip(f"cannot apply netem loss in {self.name} (sch_netem missing?): {detail}")

    def clear_loss(self) -> None:
        """Remove a qdisc set by :meth:`set_loss` (no-op if none)."""
        self.run(["tc", "qdisc", "del", "dev", "lo", "root"])


def create_namespace(prefix: str = NAME_PREFIX) -> NetNamespace:
    """Create and configure a namespace; raises NetnsUnavailable, deleting any half-made one."""
    reason = unavailable_reason()
    if reason is not None:
        raise NetnsUnavailable(reason)
    ns = NetNamespace(prefix + secrets.token_hex(4))
    _checked(["ip", "netns", "add", ns.name])
    try:
        for argv in (
            ["ip", "-n", ns.name, "link", "set", "lo", "up"],
            ["ip", "-n", ns.name, "link", "set", "lo", "multicast", "on"],
            ["ip", "-n", ns.name, "route", "add", "224.0.0.0/4", "dev", "lo"],
        ):
            _checked(argv)
    except BaseException:
        delete_namespace(ns)
        raise
    return ns


def delete_namespace(ns: NetNamespace) -> None:
    """Remove the namespace's name; it vanishes once no socket or process still uses it."""
    result = _run(["ip", "netns", "delete", ns.name])
    if result.returncode != 0 and os.path.exists(ns.path):
        raise RuntimeError(f"could not delete network namespace {ns.name}: {result.stderr.strip()}")


@contextlib.contextmanager
def entered(ns: NetNamespace) -> Iterator[NetNamespace]:
    """Run the body with the calling thread inside ``ns``; always switch back."""
    original = os.open(_own_netns_path(), os.O_RDONLY | os.O_CLOEXEC)
    try:
        target = os.open(ns.path, os.O_RDONLY | os.O_CLOEXEC)
        try:
            setns(target)
        except OSError as exc:
            raise NetnsUnavailable(f"cannot enter network namespace {ns.name}: {exc}") from exc
        finally:
            os.close(target)
        try:
            yield ns
        finally:
            # Failing to return would leave every later test in the wrong namespace.
            setns(original)
    finally:
        os.close(original)


@contextlib.contextmanager
def private_namespace() -> Iterator[NetNamespace]:
    """A fresh namespace for the ``with`` body (not entered); skips if unavailable."""
    try:
        ns = create_namespace()
    except NetnsUnavailable as exc:
        pytest.skip(str(exc))
    try:
        yield ns
    finally:
        delete_namespace(ns)


@contextlib.contextmanager
def inside_private_namespace() -> Iterator[NetNamespace]:
    """A fresh namespace with the calling thread inside it; skips if unavailable."""
    with private_namespace() as ns, contextlib.ExitStack() as stack:
        try:
            stack.enter_context(entered(ns))
        except NetnsUnavailable as exc:
            pytest.skip(str(exc))
        yield ns
