"""Text chat in Signal PDUs, heard only where the speakers' auras overlap.

A chat line is a Signal PDU from the speaker's avatar with encoding class 1 (raw binary
data, IEEE 1278.1 §6.2.80) and the UTF-8 text as its data. Clients send it to the server,
which announces it as an event on the session group; each receiver shows it when the
speaker's avatar is within the sum of both auras of its own (the MASSIVE aura rule).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from dve.client.remote import Frame, entity_key
from dve.protocol.enums import SignalEncodingClass, encoding_scheme
from dve.protocol.pdus import SignalPdu
from dve.protocol.records import EntityId

#: Encoding class raw binary data (0x4000), no TDL messages counted in the low 14 bits.
TEXT_ENCODING = encoding_scheme(SignalEncodingClass.RAW_BINARY_DATA)
MAX_TEXT_BYTES = 1024


class ChatTooLong(ValueError):
    """A chat line above :data:`MAX_TEXT_BYTES` of UTF-8."""


def chat_pdu(speaker: EntityId, text: str) -> SignalPdu:
    data = text.encode("utf-8")
    if len(data) > MAX_TEXT_BYTES:
        raise ChatTooLong(f"chat line of {len(data)} bytes above {MAX_TEXT_BYTES}")
    return SignalPdu(entity_id=speaker, encoding_scheme=TEXT_ENCODING, data=data)


def chat_text(pdu: SignalPdu) -> str | None:
    """The text of a chat Signal PDU, None for other signals (voice, data links)."""
    if pdu.encoding_scheme != TEXT_ENCODING:
        return None
    return pdu.data[: pdu.data_length // 8].decode("utf-8", "replace")


@dataclass(frozen=True)
class ChatLine:
    time: float
    speaker: EntityId
    name: str
    text: str


class ChatLog:
    """The lines this client heard, newest last."""

    def __init__(self, aura: float, keep: int = 50) -> None:
        self.aura = aura
        self.lines: deque[ChatLine] = deque(maxlen=keep)
        self.unheard = 0

    def hear(self, pdu: SignalPdu, frame: Frame, listener: int | None) -> ChatLine | None:
        """Keep the line if the speaker's aura overlaps the listener's (observers hear all)."""
        text = chat_text(pdu)
        if text is None:
            return None
        speaker = frame.find(entity_key(pdu.entity_id))
        if listener is not None:
            me = frame.find(listener)
            if speaker < 0 or me < 0:
                self.unheard += 1
                return None
            gap = float(np.linalg.norm(frame.position[speaker] - frame.position[me]))
            if gap > 2.0 * self.aura:
                self.unheard += 1
                return None
        name = frame.marking[speaker].decode("ascii", "replace") if speaker >= 0 else ""
        line = ChatLine(frame.time, EntityId(*pdu.entity_id), name, text)
        self.lines.append(line)
        return line
