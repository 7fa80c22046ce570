"""Exception classes of the wire protocol.

Every malformed datagram raises exactly one subclass of :class:`ProtocolError`, so
callers can count rejects by reason (``exc.reason``) without catching anything else.
"""

from __future__ import annotations


class ProtocolError(Exception):
    """Base class: the bytes are not a valid dve/DIS datagram."""

    reason = "protocol_error"


class TruncatedPdu(ProtocolError):
    """Fewer bytes than the header or the PDU layout needs."""

    reason = "truncated"


class UnpaddedDatum(TruncatedPdu):
    """The PDU ends right after the value of its last Variable Datum or its Signal data,
    without the padding the standard puts there (64 bits for a datum, §6.2.93; 32 bits
    for Signal data, §7.7.3), as opendis 1.0 (Python) writes Signal data.

    The strict codec rejects it; a lenient reader (:mod:`.lenient`) appends the
    ``missing`` zero bytes and counts an ``unpadded_datum`` warning. One rule for both.
    """

    reason = "unpadded_datum"

    def __init__(self, message: str, missing: int) -> None:
        super().__init__(message)
        self.missing = missing


class LengthMismatch(ProtocolError):
    """The header's length field disagrees with the bytes or the layout."""

    reason = "length_mismatch"


class BadVersion(ProtocolError):
    """A protocol version this codec does not read."""

    reason = "bad_version"


class UnknownPduType(ProtocolError):
    """A PDU type (or protocol family) with no registered layout."""

    reason = "unknown_type"


class NonFiniteValue(ProtocolError):
    """A NaN or infinite float where the standard needs a real number."""

    reason = "non_finite"


class OversizeMessage(ProtocolError):
    """A datagram, PDU or extension body above the configured maximum."""

    reason = "oversize"


class SchemaMismatch(ProtocolError):
    """An extension PDU body that is not valid msgpack or does not fit its schema."""

    reason = "schema_mismatch"


class NestingTooDeep(SchemaMismatch):
    """An extension PDU body nested deeper than any schema needs (a crafted datagram: deep
    nesting made formatting or walking the value raise RecursionError)."""

    reason = "too_deep"


class BadBundle(ProtocolError):
    """A datagram whose PDU lengths do not add up to the datagram size."""

    reason = "bad_bundle"


class EncodeError(ProtocolError):
    """A PDU record that cannot be written: a value out of range for its field."""

    reason = "encode_error"


class GroupAuthError(ProtocolError):
    """A multicast datagram that fails the group-key check (:mod:`.group_auth`)."""

    reason = "group_auth"


class MissingGroupTrailer(GroupAuthError):
    """No group trailer where a shared secret requires one."""

    reason = "missing_trailer"


class UnknownGroupKey(GroupAuthError):
    """Sealed under a group key id the receiver does not hold."""

    reason = "unknown_key"


class GroupReplay(GroupAuthError):
    """A counter already accepted, or older than the anti-replay window."""

    reason = "replay"


class GroupMacMismatch(GroupAuthError):
    """The mac does not match the bytes under the named key: forged or altered."""

    reason = "bad_mac"


class BadGroupKeyWrap(GroupAuthError):
    """A wrapped group key that does not unwrap for this session and secret."""

    reason = "bad_key_wrap"


class CaptureError(Exception):
    """A capture file (pcap/pcapng) that cannot be read."""
