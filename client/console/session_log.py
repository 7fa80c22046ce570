"""``--log FILE``: what the client saw, as JSON lines (events, chat, periodic frames)."""

from __future__ import annotations

import json
from typing import IO

from dve.client.chat import ChatLine
from dve.client.console.view import marking_text
from dve.client.remote import Frame, key_to_id
from dve.protocol.codec import AnyPdu
from dve.protocol.plain import to_plain


class SeenLog:
    """Writes one JSON object per line and flushes it, so a killed client leaves a usable log."""

    def __init__(self, handle: IO[str]) -> None:
        self.handle = handle

    def _write(self, record: dict) -> None:
        self.handle.write(json.dumps(record) + "\n")
        self.handle.flush()

    def event(self, now: float, pdu: AnyPdu) -> None:
        fields = {k: v for k, v in pdu.fields().items() if k != "header"}
        self._write({"t": now, "kind": "event", "pdu": type(pdu).__name__,
                     "fields": to_plain(fields, json=True)})

    def chat(self, line: ChatLine) -> None:
        self._write({"t": line.time, "kind": "chat", "speaker": list(line.speaker),
                     "name": line.name, "text": line.text})

    def frame(self, frame: Frame, summary: dict[str, float]) -> None:
        entities = [
            {"id": list(key_to_id(int(k))), "marking": marking_text(m),
             "position": [round(float(v), 4) for v in p], "age": round(float(a), 4)}
            for k, m, p, a in zip(frame.keys, frame.marking, frame.position, frame.age,
                                  strict=True)
        ]
        self._write({"t": frame.time, "kind": "frame", "entities": entities, "stats": summary})

    def note(self, now: float, text: str) -> None:
        self._write({"t": now, "kind": "note", "text": text})
