"""The Simulation Management PDUs that real exercises carry (IEEE 1278.1-2012 §7.5).

A simulation manager asks entities to act (Action Request, §7.5.7) and hears back (Action
Response, §7.5.8), queries their data (Data Query, §7.5.9), and receives their event
reports (Event Report, §7.5.12) and free-form comments (Comment, §7.5.13). dve reads and
writes them byte for byte so that captures of other simulators decode field by field.

Every one opens with the two identifiers of the simulation management header (§6.2.81),
and all but Data Query end with a Datum Specification record (§6.2.18): the counts, then
the Fixed Datum records (§6.2.37), then the Variable Datum records (§6.2.93) padded to 64
bits. Data Query instead lists only datum *identifiers*, 32 bits each (the Data Query
Datum Specification record, §6.2.17). Set Data and Data (``pdus.py``) share this base.

Sizes without variable parts (checked by the tests): Action Request, Action Response, Data
Query and Event Report 40, Comment 32.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from dve.protocol.header import PduType
from dve.protocol.header import ProtocolFamily as Family
from dve.protocol.layout import U32, Count, Pad
from dve.protocol.pdu_base import Pdu
from dve.protocol.records import EntityId, FixedDatum, VariableDatum
from dve.protocol.tails import RecordList, U32List, VariableDatums

#: Originating ID and Receiving ID, the simulation management header (§6.2.81).
ORIGIN_AND_RECEIVER: tuple[tuple[str, Any], ...] = (
    ("originating_id", EntityId),
    ("receiving_id", EntityId),
)

#: The counts of a Datum Specification record (§6.2.18); its records are the PDU's tails.
_DATUM_COUNTS: tuple[tuple[str, Any], ...] = (
    ("number_of_fixed_datums", Count(U32, "fixed_datums")),
    ("number_of_variable_datums", Count(U32, "variable_datums")),
)


def datum_fields(*middle: tuple[str, Any]) -> tuple[tuple[str, Any], ...]:
    """The fixed layout of a PDU with a Datum Specification record: the header ids, the
    PDU's own ``middle`` fields, then the record's two counts."""
    return (*ORIGIN_AND_RECEIVER, *middle, *_DATUM_COUNTS)


class DatumSpecificationPdu(Pdu):
    """Base of the Simulation Management PDUs that end with Fixed and Variable Datums.

    Subclasses set ``FIELDS`` with :func:`datum_fields`; the tails are the same for all.
    """

    FAMILY = Family.SIMULATION_MANAGEMENT
    FIELDS = datum_fields()
    TAILS = (
        ("fixed_datums", RecordList(FixedDatum)),
        ("variable_datums", VariableDatums()),
    )

    if TYPE_CHECKING:
        originating_id: EntityId
        receiving_id: EntityId
        number_of_fixed_datums: int
        number_of_variable_datums: int
        fixed_datums: tuple[FixedDatum, ...]
        variable_datums: tuple[VariableDatum, ...]


class ActionRequestPdu(DatumSpecificationPdu):
    """Action Request (type 16), §7.5.7: a simulation manager asks an entity to act.

    ``action_id`` is the Action ID (SISO-REF-010 UID 71), 32 bits.
    """

    PDU_TYPE = PduType.ACTION_REQUEST
    FIELDS = datum_fields(("request_id", U32), ("action_id", U32))

    if TYPE_CHECKING:
        request_id: int
        action_id: int


class ActionResponsePdu(DatumSpecificationPdu):
    """Action Response (type 17), §7.5.8: the answer to an Action Request.

    ``request_status`` is the Request Status (SISO-REF-010 UID 72), 32 bits.
    """

    PDU_TYPE = PduType.ACTION_RESPONSE
    FIELDS = datum_fields(("request_id", U32), ("request_status", U32))

    if TYPE_CHECKING:
        request_id: int
        request_status: int


class DataQueryPdu(Pdu):
    """Data Query (type 18), §7.5.9: which fixed and variable datums an entity should send.

    ``time_interval`` is the time between Data PDUs in DIS timestamp form (0: send once).
    The query names datums by their 32-bit IDs only (Data Query Datum Specification,
    §6.2.17), so it has no values and no padding.
    """

    PDU_TYPE = PduType.DATA_QUERY
    FAMILY = Family.SIMULATION_MANAGEMENT
    FIELDS = (
        *ORIGIN_AND_RECEIVER,
        ("request_id", U32),
        ("time_interval", U32),
        ("number_of_fixed_datum_ids", Count(U32, "fixed_datum_ids")),
        ("number_of_variable_datum_ids", Count(U32, "variable_datum_ids")),
    )
    TAILS = (("fixed_datum_ids", U32List()), ("variable_datum_ids", U32List()))

    if TYPE_CHECKING:
        originating_id: EntityId
        receiving_id: EntityId
        request_id: int
        time_interval: int
        number_of_fixed_datum_ids: int
        number_of_variable_datum_ids: int
        fixed_datum_ids: tuple[int, ...]
        variable_datum_ids: tuple[int, ...]


class EventReportPdu(DatumSpecificationPdu):
    """Event Report (type 21), §7.5.12: an entity reports a significant event.

    ``event_type`` is the Event Type (SISO-REF-010 UID 73), 32 bits, then 32 bits of padding.
    """

    PDU_TYPE = PduType.EVENT_REPORT
    FIELDS = datum_fields(("event_type", U32), ("_pad", Pad(4)))

    if TYPE_CHECKING:
        event_type: int


class CommentPdu(DatumSpecificationPdu):
    """Comment (type 22), §7.5.13: arbitrary messages, carried in Variable Datum records.

    The standard's Comment carries Variable Datums only, but it keeps the Number of Fixed
    Datum Records field; like Wireshark and opendis, dve reads Fixed Datum records when
    that count is not zero, so such a PDU re-encodes byte for byte.
    """

    PDU_TYPE = PduType.COMMENT


__all__ = [
    "ORIGIN_AND_RECEIVER",
    "ActionRequestPdu",
    "ActionResponsePdu",
    "CommentPdu",
    "DataQueryPdu",
    "DatumSpecificationPdu",
    "EventReportPdu",
    "datum_fields",
]
