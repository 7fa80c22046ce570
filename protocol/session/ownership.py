"""The ownership rules every receiver of a Transfer Ownership announce applies alike."""

from __future__ import annotations

from dve.protocol.enums import TransferRole
from dve.protocol.pdus import TransferOwnershipPdu


def released_to_server(pdu: TransferOwnershipPdu) -> bool:
    """Whether an announce hands the entity back to the simulator it belongs to: "a grant
    back to the server is a release", and the entity is server-owned again.

    The receiver is then the entity's own (site, application), whoever sent the announce
    (the server names itself when a client releases or loses an entity; a recording or a
    relay keeps that meaning), so only the receiver and the entity are compared."""
    return tuple(pdu.receiving_id[:2]) == tuple(pdu.transfer_entity_id[:2])


def is_announce(pdu: object) -> bool:
    """Whether ``pdu`` is an ownership announce (the only transfer that changes owners)."""
    return isinstance(pdu, TransferOwnershipPdu) and pdu.transfer_type == TransferRole.ANNOUNCE
