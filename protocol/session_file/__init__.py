"""The ``.dvr`` session file: a recorded dve session (docs/SESSION_FILE_FORMAT.md).

Sans-I/O: bytes in, records out and records in, bytes out; the recorder and the replayer
do the file I/O. Four jobs, one module each: :mod:`.format` (the header, chunk and trailer
layout, its encoders and decoders), :mod:`.scan` (reading a file whatever its writer left,
damage reports, repair), :mod:`.index` (where each PDU of a record chunk lies) and
:mod:`.world_state` (the replayed world at an instant: what a seek or a late joiner of a
replay starts from). The names below are the package's public API.
"""

from dve.protocol.session_file.format import (
    CHUNK_HEAD_SIZE,
    FILE_MAGIC,
    FLAG_UNICAST,
    FORMAT_VERSION,
    INDEX_DTYPE,
    RECORD_BYTES,
    TRAILER_SIZE,
    DamagedChunk,
    DamagedHeader,
    NotASessionFile,
    RecordChunk,
    RecordError,
    SessionEncoder,
    SessionFileError,
    SessionHeader,
    StartState,
    UnsupportedVersion,
    chunk_from_datagrams,
    decode_header,
    encode_header,
    gather,
    ipv4_int,
    ipv4_str,
    load_records,
)
from dve.protocol.session_file.index import (
    PduIndex,
    entity_state_rows,
    entity_state_starts,
    event_records,
    index_pdus,
    latest_rows,
    packed_entity_keys,
)
from dve.protocol.session_file.scan import Damage, SessionScan, repaired, scan
from dve.protocol.session_file.world_state import MERGE_ROWS, SessionState

__all__ = [
    "CHUNK_HEAD_SIZE",
    "FILE_MAGIC",
    "FLAG_UNICAST",
    "FORMAT_VERSION",
    "INDEX_DTYPE",
    "MERGE_ROWS",
    "RECORD_BYTES",
    "TRAILER_SIZE",
    "Damage",
    "DamagedChunk",
    "DamagedHeader",
    "NotASessionFile",
    "PduIndex",
    "RecordChunk",
    "RecordError",
    "SessionEncoder",
    "SessionFileError",
    "SessionHeader",
    "SessionScan",
    "SessionState",
    "StartState",
    "UnsupportedVersion",
    "chunk_from_datagrams",
    "decode_header",
    "encode_header",
    "entity_state_rows",
    "entity_state_starts",
    "event_records",
    "gather",
    "index_pdus",
    "ipv4_int",
    "ipv4_str",
    "latest_rows",
    "load_records",
    "packed_entity_keys",
    "repaired",
    "scan",
]
