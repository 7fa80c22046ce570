"""The SISO-REF-010 enumerations dve reads and writes, one ``IntEnum`` per table.

DIS leaves the meaning of its enumerated fields to SISO-REF-010 ("Reference for
Enumerations for Simulation Interoperability"); each class below names the table by its
UID and title there (the UIDs are also those the open-dis DIS 7 layouts cite beside each
field). Short tables are listed whole, long ones (Country, Force ID) only as far as dve
uses them; a field a peer fills with a value not listed here is still decoded, as a plain
``int``. PDU types and protocol families live beside the header
(:mod:`dve.protocol.header`).
"""

from __future__ import annotations

from enum import IntEnum


class ProtocolVersion(IntEnum):
    """UID 3, DIS Protocol Version (PDU header byte 0)."""

    OTHER = 0
    DIS_PDU_VERSION_1_0 = 1  # DIS PDU version 1.0 (May 92)
    IEEE_1278_1993 = 2
    DIS_APPLICATIONS_2_0_3 = 3  # DIS Applications Version 2.0.3 (May 93)
    DIS_APPLICATIONS_2_0_4 = 4  # DIS Application Protocols Version 2.0.4 (March 1994)
    IEEE_1278_1_1995 = 5
    IEEE_1278_1A_1998 = 6
    IEEE_1278_1_2012 = 7


class ForceId(IntEnum):
    """UID 6, Force ID (Entity State and Create/Remove receivers' side of a conflict)."""

    OTHER = 0
    FRIENDLY = 1
    OPPOSING = 2
    NEUTRAL = 3


class EntityKind(IntEnum):
    """UID 7, Entity Kind (first byte of the Entity Type record, IEEE 1278.1-2012 §6.2.30).

    dve sends platforms (crates, balls, the haptic tool), life forms (avatars) and
    cultural features (walls, floors, ramps: the world's static geometry).
    """

    OTHER = 0
    PLATFORM = 1
    MUNITION = 2
    LIFE_FORM = 3
    ENVIRONMENTAL = 4
    CULTURAL_FEATURE = 5
    SUPPLY = 6
    RADIO = 7
    EXPENDABLE = 8
    SENSOR_EMITTER = 9


class PlatformDomain(IntEnum):
    """UID 8, Platform Domain (Entity Type's domain byte when the kind is Platform)."""

    OTHER = 0
    LAND = 1
    AIR = 2
    SURFACE = 3
    SUBSURFACE = 4
    SPACE = 5


class Country(IntEnum):
    """UID 29, Country; dve's entities belong to no country (Other)."""

    OTHER = 0


class DeadReckoningAlgorithm(IntEnum):
    """UID 44, Dead Reckoning Algorithm (Entity State byte 88, IEEE 1278.1-2012 Annex E).

    DRM(a,b,c) names: F/R fixed or rotating orientation, P/V first or second order in
    position, W/B world or body axes for velocity and acceleration.
    """

    OTHER = 0
    STATIC = 1  # Static (non-moving entity)
    FPW = 2  # DRM(F,P,W)
    RPW = 3  # DRM(R,P,W)
    RVW = 4  # DRM(R,V,W)
    FVW = 5  # DRM(F,V,W)
    FPB = 6  # DRM(F,P,B)
    RPB = 7  # DRM(R,P,B)
    RVB = 8  # DRM(R,V,B)
    FVB = 9  # DRM(F,V,B)


class StopFreezeReason(IntEnum):
    """UID 67, Stop/Freeze Reason."""

    OTHER = 0
    RECESS = 1
    TERMINATION = 2
    SYSTEM_FAILURE = 3
    SECURITY_VIOLATION = 4
    ENTITY_RECONSTITUTION = 5
    STOP_FOR_RESET = 6
    STOP_FOR_RESTART = 7
    ABORT_TRAINING_RETURN_TO_TACTICAL_OPERATIONS = 8


class AcknowledgeFlag(IntEnum):
    """UID 69, Acknowledge Acknowledge Flag: which request an Acknowledge PDU answers."""

    CREATE_ENTITY = 1
    REMOVE_ENTITY = 2
    START_RESUME = 3
    STOP_FREEZE = 4
    TRANSFER_OWNERSHIP = 5


class AcknowledgeResponseFlag(IntEnum):
    """UID 70, Acknowledge Response Flag."""

    OTHER = 0
    ABLE_TO_COMPLY = 1
    UNABLE_TO_COMPLY = 2
    PENDING_OPERATOR_ACTION = 3


class CollisionType(IntEnum):
    """UID 189, Collision Type."""

    INELASTIC = 0
    ELASTIC = 1
    BOOM_NOZZLE_HAS_CLEARED = 55


class TransferType(IntEnum):
    """UID 224, Transfer Control Transfer Type (the Transfer Ownership PDU's transfer type).

    dve's use: a client asks for an entity with an automatic pull (the server decides at
    once, no operator); the server announces every change of owner with a push to the new
    owner (itself when a client lets go), and an owner lets go with a push to the server.
    Values 3 and 6 are "Not Used" in the table.
    """

    OTHER = 0
    PUSH_TRANSFER_ENTITY = 1
    AUTOMATIC_PULL_TRANSFER_ENTITY = 2
    PUSH_TRANSFER_ENVIRONMENTAL_PROCESS = 4
    AUTOMATIC_PULL_TRANSFER_ENVIRONMENTAL_PROCESS = 5
    CANCEL_TRANSFER = 7
    MANUAL_PULL_TRANSFER_ENTITY = 8
    MANUAL_PULL_TRANSFER_ENVIRONMENTAL_PROCESS = 9
    REMOVE_ENTITY = 10


class TransferRole:
    """The transfer types dve's ownership protocol uses, by role (docs/SESSION_PROTOCOL.md,
    "Ownership"). A release and an announcement are both pushes: the server hears only
    clients' pushes (releases) and clients hear only the server's (announcements)."""

    REQUEST = TransferType.AUTOMATIC_PULL_TRANSFER_ENTITY
    RELEASE = TransferType.PUSH_TRANSFER_ENTITY
    ANNOUNCE = TransferType.PUSH_TRANSFER_ENTITY


class SignalEncodingClass(IntEnum):
    """UID 270, Signal Encoding Class: the top two bits of the Signal PDU's encoding scheme."""

    ENCODED_AUDIO = 0
    RAW_BINARY_DATA = 1
    APPLICATION_SPECIFIC_DATA = 2
    DATABASE_INDEX = 3


#: The encoding class sits in bits 14-15 of the Signal PDU's 16-bit Encoding Scheme; bits
#: 0-13 hold the Signal Encoding Type (UID 271) for audio, or the count of TDL messages.
ENCODING_CLASS_SHIFT = 14


def encoding_scheme(encoding_class: SignalEncodingClass, low_bits: int = 0) -> int:
    """The Signal PDU's encoding scheme word for a class and its 14 low bits."""
    if not 0 <= low_bits < 1 << ENCODING_CLASS_SHIFT:
        raise ValueError(f"encoding type/count {low_bits} does not fit 14 bits")
    return (int(encoding_class) << ENCODING_CLASS_SHIFT) | low_bits
