"""Shared fixtures. Network-namespace machinery lives in tests/netns.py."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from netns import NetNamespace, inside_private_namespace, private_namespace


@pytest.fixture
def netns() -> Iterator[NetNamespace]:
    """A private network namespace (only ``lo``) that the test's thread runs inside.

    Request it before any fixture that opens sockets: sockets stay in the namespace
    they were created in.
    """
    with inside_private_namespace() as ns:
        yield ns


@pytest.fixture
def netns_outside() -> Iterator[NetNamespace]:
    """A private network namespace the test does *not* enter: run processes in it."""
    with private_namespace() as ns:
        yield ns
