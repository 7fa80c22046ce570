"""``dve inspect`` and ``dve export``: what a recorded session holds, and the same records
as a pcap (one PDU per UDP datagram, so Wireshark's DIS dissector shows each) or JSON lines.

Both read through the replayer's sources, so a ``.dvr`` file that was killed mid-write or
has damaged chunks is summarised and exported up to what is readable, with the damage
named; a pcap/pcapng capture is accepted as input too.
"""

from __future__ import annotations

import datetime as dt
import json
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dve.client.sessions.replay_sources import SessionSource, open_source
from dve.extras import require
from dve.protocol.batch import decode_entity_states
from dve.protocol.codec import pdu_class
from dve.protocol.errors import ProtocolError
from dve.protocol.jsonio import pdu_name, pdu_to_json
from dve.protocol.lenient import Leniency, Part, UnknownPdu, read_dis, unknown_name
from dve.protocol.lenient_index import lenient_index
from dve.protocol.pcap import write_pcap
from dve.protocol.session_file.format import ipv4_str
from dve.protocol.session_file.index import entity_state_rows, packed_entity_keys
from dve.protocol.session_file.world_state import SessionState

#: A silence longer than this between records is reported as a gap.
GAP_S = 1.0
#: Track points kept per entity for the map (evenly thinned).
TRACK_POINTS = 2000


class InspectError(Exception):
    """An output that cannot be written."""


@dataclass
class SessionSummary:
    """What ``dve inspect`` prints (and plots)."""

    name: str
    start_time: float
    duration: float
    records: int = 0
    pdus: int = 0
    bytes: int = 0
    unicast: int = 0
    not_dis: int = 0
    by_type: Counter[str] = field(default_factory=Counter)
    entities: int = 0
    start_entities: int = 0
    #: per second of the session: bytes, PDUs, distinct entities heard, entities known so
    #: far (the start state's and every one heard since)
    bytes_per_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    pdus_per_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    entities_per_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    known_per_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    gaps: list[tuple[float, float]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    #: What reading other software's datagrams forgave (:mod:`dve.protocol.lenient`).
    leniency: Leniency = field(default_factory=Leniency)
    world_hash: str = ""
    closed: bool = True
    #: entity key -> (t, x, y) samples for the map
    tracks: dict[int, list[np.ndarray]] = field(default_factory=dict)

    def lines(self) -> list[str]:
        out = [f"session   {self.name}",
               f"start     {_utc(self.start_time)}   duration {self.duration:.3f} s",
               f"records   {self.records} datagrams, {self.pdus} PDUs, {self.bytes} bytes "
               f"({self.unicast} unicast control replies, {self.not_dis} not DIS)",
               f"entities  {self.entities} seen ({self.start_entities} in the start state)"]
        if self.world_hash:
            out.append(f"world     sha256 {self.world_hash[:16]}…")
        out.append("PDUs by type:")
        out += [f"  {name:22s} {count:>10d}" for name, count in self.by_type.most_common()]
        if len(self.bytes_per_s):
            rate = self.bytes_per_s
            out.append(f"bytes/s   mean {rate.mean():,.0f}  min {rate.min():,.0f}  "
                       f"max {rate.max():,.0f}  (per second: "
                       f"{' '.join(f'{v / 1e3:.0f}k' for v in rate[:20])}"
                       f"{' …' if len(rate) > 20 else ''})")
        out.append(f"gaps > {GAP_S:g} s: " + (", ".join(f"{a:.2f}..{b:.2f} s"
                                                    for a, b in self.gaps) or "none"))
        out += [f"warning   {w}" for w in self.warnings]
        out += [f"warning   {name} {count} (read leniently)"
                for name, count in sorted(self.leniency.counts.items())]
        return out


def _utc(epoch: float) -> str:
    return dt.datetime.fromtimestamp(epoch, dt.UTC).isoformat(timespec="milliseconds")


def _name_of(pdu_type: int, family: int) -> str:
    try:
        return pdu_name(pdu_class(pdu_type, family))
    except ProtocolError:
        return unknown_name(pdu_type)


def summarise(path: str | Path, port: int | None = None, tracks: bool = False,
              out: Callable[[str], None] = print) -> SessionSummary:
    """Walk every chunk once: counts, per-second rates, gaps, entities (and tracks)."""
    source = open_source(path, port)
    header = source.header
    seconds = int(source.duration_ns // 1_000_000_000) + 1
    summary = SessionSummary(
        Path(path).name, header.start_time, source.duration_ns / 1e9,
        bytes_per_s=np.zeros(seconds), pdus_per_s=np.zeros(seconds),
        entities_per_s=np.zeros(seconds), warnings=list(source.warnings),
        world_hash=header.world_hash)
    start = header.start_state
    seen: set[int] = set()
    heard: list[np.ndarray] = []  # (second, key) pairs
    start_keys = np.zeros(0, np.int64)
    if start is not None and start.entities:
        _, rows = SessionState(start).entity_rows()  # fixed parts: heads do not matter here
        summary.start_entities = len(rows)
        start_keys = np.unique(packed_entity_keys(rows))
        if tracks:  # every track begins where the start state has the entity
            _add_tracks(summary.tracks, packed_entity_keys(rows), rows,
                        np.zeros(len(rows), np.int64))
    last_t = None
    for chunk in source.each(summary.warnings.append):
        t = chunk.time_ns.astype(np.int64)
        second = np.minimum(t // 1_000_000_000, seconds - 1)
        summary.records += len(chunk)
        summary.bytes += int(chunk.length.sum(dtype=np.int64))
        summary.unicast += int((chunk.flags & 1).sum())
        np.add.at(summary.bytes_per_s, second, chunk.length.astype(np.float64))
        pdus = lenient_index(chunk, summary.leniency)
        summary.not_dis += int((~pdus.valid).sum())
        summary.pdus += len(pdus.record) + int((~pdus.valid).sum())
        np.add.at(summary.pdus_per_s, second[pdus.record], 1.0)
        kinds = np.stack([pdus.types(chunk.payload), pdus.families(chunk.payload)], axis=1)
        values, counts = np.unique(kinds, axis=0, return_counts=True) if len(kinds) else \
            (np.zeros((0, 2), np.uint8), np.zeros(0, np.int64))
        for (pdu_type, family), count in zip(values.tolist(), counts.tolist(), strict=True):
            summary.by_type[_name_of(pdu_type, family)] += count
        keys, rows, record = entity_state_rows(chunk, pdus)
        if len(keys):
            seen.update(np.unique(keys).tolist())
            heard.append(np.unique(np.stack([second[record], keys], axis=1), axis=0))
            if tracks:
                _add_tracks(summary.tracks, keys, rows, t[record])
        times = np.sort(t) / 1e9
        edges = np.concatenate(([last_t] if last_t is not None else [], times))
        gaps = np.flatnonzero(np.diff(edges) > GAP_S)
        summary.gaps += [(float(edges[g]), float(edges[g + 1])) for g in gaps.tolist()]
        last_t = float(times[-1]) if len(times) else last_t
    summary.entities = len(seen | set(start_keys.tolist()))
    summary.known_per_s = np.full(seconds, float(len(start_keys)))
    if heard:
        pairs = np.unique(np.concatenate(heard), axis=0)
        np.add.at(summary.entities_per_s, pairs[:, 0], 1.0)
        keys, first = np.unique(pairs[:, 1], return_index=True)  # pairs sort by second
        new = ~np.isin(keys, start_keys)
        arrivals = np.bincount(pairs[first[new], 0], minlength=seconds)[:seconds]
        summary.known_per_s += np.cumsum(arrivals)
    return summary


def _add_tracks(tracks: dict[int, list[np.ndarray]], keys: np.ndarray, rows: np.ndarray,
                times: np.ndarray) -> None:
    batch = decode_entity_states(np.ascontiguousarray(rows).tobytes())
    order = np.argsort(keys, kind="stable")
    keys, where, times = keys[order], batch.location[order], times[order]
    bounds = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1], True])
    for lo, hi in zip(bounds[:-1].tolist(), bounds[1:].tolist(), strict=True):
        sample = np.column_stack([times[lo:hi] / 1e9, where[lo:hi, 0], where[lo:hi, 1]])
        tracks.setdefault(int(keys[lo]), []).append(sample)


def plot(summary: SessionSummary, path: str | Path) -> None:
    """PDU rate and entity count over time, and a top-down map of every entity's track."""
    matplotlib = require("matplotlib", "plots")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, (rates, world) = plt.subplots(1, 2, figsize=(14, 6))
    seconds = np.arange(len(summary.pdus_per_s))
    rates.plot(seconds, summary.pdus_per_s, label="PDUs/s", color="tab:blue")
    rates.set_xlabel("session time (s)")
    rates.set_ylabel("PDUs per second", color="tab:blue")
    counts = rates.twinx()
    counts.plot(seconds, summary.known_per_s, label="entities known", color="tab:orange")
    counts.plot(seconds, summary.entities_per_s, label="entities heard that second",
                color="tab:orange", linestyle=":")
    counts.set_ylabel("entities", color="tab:orange")
    counts.legend(loc="upper right")
    for a, b in summary.gaps:
        rates.axvspan(a, b, color="red", alpha=0.2)
    rates.set_title(f"{summary.name}: PDU rate and entities")
    for samples in summary.tracks.values():
        track = np.concatenate(samples)
        step = max(1, len(track) // TRACK_POINTS)
        world.plot(track[::step, 1], track[::step, 2], linewidth=0.8)
        world.plot(track[-1, 1], track[-1, 2], "k.", markersize=3)
    world.set_aspect("equal", adjustable="datalim")
    world.set_xlabel("x (m)")
    world.set_ylabel("y (m)")
    world.set_title(f"entity tracks ({len(summary.tracks)} entities, top-down)")
    figure.tight_layout()
    try:
        figure.savefig(path, dpi=100)
    except OSError as exc:
        raise InspectError(f"cannot write {path}: {exc.strerror}") from exc
    finally:
        plt.close(figure)


# ------------------------------------------------------------------------------ export


def _pdus(source: SessionSource, leniency: Leniency, out: Callable[[str], None]
          ) -> Iterator[tuple[float, tuple[str, int], tuple[str, int], Part | bytes]]:
    """(epoch time, source, destination, PDU) of every PDU, read leniently (each part's
    bytes repaired where something was forgiven); a datagram that holds no readable PDU
    is not DIS and comes out whole, as bytes."""
    start = source.header.start_time
    for chunk in source.each(out):
        for i in range(len(chunk)):
            when = start + int(chunk.time_ns[i]) / 1e9
            src = (ipv4_str(chunk.src_addr[i]), int(chunk.src_port[i]))
            dst = (ipv4_str(chunk.dst_addr[i]), int(chunk.dst_port[i]))
            datagram = chunk.datagram(i)
            read = read_dis(datagram, leniency)
            for part in read.parts if read is not None else (datagram,):
                yield when, src, dst, part


def _opened(path: str | Path, port: int | None, out: Callable[[str], None]) -> SessionSource:
    """The source, its scan's warnings (damage, no final index) told as inspect and replay
    tell them."""
    source = open_source(path, port)
    for warning in source.warnings:
        out(warning)
    return source


def _report(leniency: Leniency, out: Callable[[str], None]) -> None:
    for name, count in sorted(leniency.counts.items()):
        out(f"{count} {name} (read leniently)")


def export_pcap(path: str | Path, target: str | Path, port: int | None = None,
                out: Callable[[str], None] = print) -> int:
    """A classic pcap, one PDU per UDP datagram to port 3000 (source and group kept)."""
    source = _opened(path, port, out)
    leniency = Leniency()
    count = 0
    try:
        with open(target, "wb") as handle:
            handle.write(write_pcap([]))  # the global header alone
            for when, src, dst, pdu in _pdus(source, leniency, out):
                data = pdu.data if isinstance(pdu, Part) else pdu
                # one call per PDU, so each keeps its own source and group; skip the header
                handle.write(write_pcap([(when, data)], src=src, dst=(dst[0], 3000))[24:])
                count += 1
    except OSError as exc:
        raise InspectError(f"cannot write {target}: {exc.strerror}") from exc
    _report(leniency, out)
    return count


def export_jsonl(path: str | Path, target: str | Path, port: int | None = None,
                 out: Callable[[str], None] = print) -> int:
    """One JSON object per PDU: time, source, destination and every field (or the raw
    bytes and the reason, for PDUs the codec cannot read)."""
    source = _opened(path, port, out)
    start = source.header.start_time
    leniency = Leniency()
    count = 0
    try:
        with open(target, "w") as handle:
            for when, src, dst, pdu in _pdus(source, leniency, out):
                line = {"t": round(when - start, 9), "time": when, "src": f"{src[0]}:{src[1]}",
                        "dst": f"{dst[0]}:{dst[1]}"}
                line.update(_json_of(pdu))
                handle.write(json.dumps(line) + "\n")
                count += 1
    except OSError as exc:
        raise InspectError(f"cannot write {target}: {exc.strerror}") from exc
    _report(leniency, out)
    return count


def _json_of(pdu: Part | bytes) -> dict[str, object]:
    """Every field; an unknown type's header and body; the raw bytes and the reason for
    a PDU the codec rejects, or a datagram that is not DIS."""
    if not isinstance(pdu, Part):
        return {"raw": pdu.hex(), "error": "not DIS: no readable PDU"}
    item = pdu.item
    if isinstance(item, ProtocolError):
        return {"raw": pdu.data.hex(), "error": f"{type(item).__name__}: {item}"}
    if isinstance(item, UnknownPdu):
        return {"pdu": item.name, "header": item.header._asdict(), "body": item.body.hex()}
    return pdu_to_json(item)


