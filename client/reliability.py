"""The client's event recovery (gap detection, Nack with back-off): the session protocol's
:mod:`dve.protocol.session.recovery`, under the name the client's modules import."""

from __future__ import annotations

from dve.protocol.session.recovery import BEHIND_RUN, DEFAULT_WINDOW, EventRecovery

__all__ = ["BEHIND_RUN", "DEFAULT_WINDOW", "EventRecovery"]
