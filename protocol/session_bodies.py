"""What the server and every client agree on about the bodies a session brings into the
world, beside the wire format: the avatar capsule, the tracked hands, the haptic tool,
and the spatial model (MASSIVE aura) every entity is given.

The server builds these bodies; clients and the viewer draw them and reason about them
with the same numbers, so they live here rather than in either side (docs/SESSION_PROTOCOL.md,
"What the server does in detail").
"""

from __future__ import annotations

#: The avatar: a kinematic capsule standing upright (metres).
AVATAR_RADIUS = 0.3
AVATAR_HALF_LENGTH = 0.6
#: A tracked hand (TrackerState sensors 1 and 2): a kinematic sphere.
HAND_RADIUS = 0.08
#: A haptic tool's coupled body: a dynamic sphere.
TOOL_RADIUS = 0.05
#: Aura of every entity per medium (visual, audio, text, haptic), metres.
AURA = (2.0, 5.0, 5.0, 0.5)
