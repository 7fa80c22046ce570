"""``dve record --max-size`` keeps its bound when datagrams arrive before the header.

The recorder joins its groups before it fetches the late-join snapshot (so no event between
the two is lost), and what arrives meanwhile is buffered before the header, whose size
(the snapshot) the size check cannot know yet. A slow snapshot on a loaded machine let a
12 kB recording end at 14 kB. Once the header is written, the newest buffered records that
no longer fit are dropped (counted) and the recording stops at its bound.
"""

from __future__ import annotations

from pathlib import Path

from test_session_file import _header

from dve.client.sessions.record import Recorder, RecordOptions, SessionSink
from dve.protocol.session_file import RECORD_BYTES, SessionEncoder, scan

LIMIT = 12 * 1024


def test_drop_newest_forgets_the_last_record_and_its_bytes() -> None:
    encoder = SessionEncoder()
    encoder.add(1, 2, 3, 4, 5, b"first")
    before = encoder.pending_bytes
    encoder.add(6, 7, 8, 9, 10, b"second!")
    assert encoder.drop_newest() == len(b"second!") + RECORD_BYTES
    assert encoder.pending == 1 and encoder.pending_bytes == before


def test_records_buffered_before_the_header_keep_the_size_bound(tmp_path: Path) -> None:
    path = tmp_path / "small.dvr"
    recorder = Recorder(RecordOptions(output=path, max_size=LIMIT), out=lambda _: None)
    recorder.sink = sink = SessionSink(path)
    for i in range(40):  # 40 bundles of 300 bytes while the snapshot is fetched
        recorder._add(i * 1000, 1, 2, 3, 3000, bytes([i]) * 300)
    recorder.header = header = _header()
    sink.write(sink.encoder.start(header))
    recorder._keep_within_max_size()
    assert recorder.stats.stopped == f"size limit {LIMIT} bytes"
    assert recorder.stats.rejects["over_size_limit"] > 0
    recorder._add(99_000, 1, 2, 3, 3000, b"x" * 300)  # full: nothing more is taken
    recorder._flush()
    sink.close()
    data = path.read_bytes()
    assert len(data) <= LIMIT and scan(data).closed
    kept = 40 - recorder.stats.rejects["over_size_limit"]
    assert kept > 0  # the oldest ones, which fit, are kept
