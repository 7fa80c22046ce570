#!/usr/bin/env python3
"""Entity State codec benchmark: dve's batch codec, dve's scalar codec and opendis 1.0.

Measures, in one run and on the same N Entity State PDUs with varied values:

(a) batch:   ``encode_entity_states`` + ``decode_entity_states`` of the N rows;
(b) scalar:  ``dve.protocol.codec.encode`` + ``decode`` of each of the N PDU records;
(c) opendis: ``serialize`` + ``PduFactory.createPdu`` of each of N pre-built opendis PDUs.

Each figure is PDUs per second for encode + decode. The three codecs run in interleaved
rounds (batch, scalar, opendis, batch, ...), so that load from other processes on this
shared machine hits all of them alike, and the headline rate is each codec's best round
(the least disturbed one, as ``timeit`` recommends); the medians are in the JSON too.
As in ``timeit``, a round lasts at least 0.2 s: the batch codec is called several times
back to back and timed per call (its steady state, as in a server encoding every tick);
its first call of each round, after the other codecs ran, is reported apart as the
cold figure (``batch_cold_*``), which is mostly first-touch page faults.
The garbage collector is paused inside each timed phase, as ``timeit`` does. Before timing,
a sample of rows is checked to give identical bytes from all three codecs (and to decode
back to the values); the script exits with status 1 if it does not.

Usage: ``python bench/bench_codec.py [--quick] [--n N] [--repeats R] [--json PATH]``
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import gc
import io
import json
import statistics
import sys
import time
import timeit
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dve.protocol.batch import (
    ESPDU_SIZE,
    EntityStateBatch,
    decode_entity_states,
    encode_entity_states,
)
from dve.protocol.codec import decode, encode
from dve.protocol.header import PduHeader
from dve.protocol.pdus import EntityStatePdu
from dve.protocol.records import (
    DeadReckoningParameters,
    EntityId,
    EntityMarking,
    EntityType,
    EulerAngles,
    Vector3Double,
    Vector3Float,
)

try:
    from opendis import dis7
    from opendis.DataOutputStream import DataOutputStream
    from opendis.PduFactory import createPdu
except ImportError:  # pragma: no cover - the bench extra installs it
    sys.exit("bench_codec needs opendis 1.0: pip install --no-deps opendis==1.0 (its metadata "
             "pins numpy < 2; see the README)")

DEFAULT_N = 100_000
QUICK_N = 2_000
SANITY_SAMPLE = 500
TARGETS = {"batch_vs_opendis": 200, "scalar_vs_opendis": 10}
#: glibc's mallopt parameters, and values that keep a 29 MB working set in the heap (32 MiB
#: is the largest mmap threshold glibc accepts on 64-bit).
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
KEEP_BYTES, MMAP_BYTES = 512 << 20, 32 << 20
#: A round of a fast phase lasts at least this long (``timeit``'s autorange uses 0.2 s).
MIN_ROUND_S = 0.2


def progress(message: str) -> None:
    print(f"[bench_codec] {message}", file=sys.stderr, flush=True)


# --- inputs -------------------------------------------------------------------------------


def make_batch(n: int, seed: int = 1278) -> EntityStateBatch:
    """N entities with varied, wire-exact values (float32 columns hold float32 values)."""
    rng = np.random.default_rng(seed)
    batch = EntityStateBatch.zeros(n)
    index = np.arange(n)
    batch.entity_id[:, 0] = 1 + index % 7
    batch.entity_id[:, 1] = 1 + (index // 7) % 5
    batch.entity_id[:, 2] = index % 65536
    scale = np.where(rng.random((n, 1)) < 0.01, 1e9, 1e5)  # a few far-away entities
    batch.location[:] = rng.uniform(-1.0, 1.0, (n, 3)) * scale
    batch.linear_velocity[:] = rng.normal(0.0, 30.0, (n, 3)).astype(np.float32)
    batch.orientation[:] = rng.uniform(-np.pi, np.pi, (n, 3)).astype(np.float32)
    batch.dr_algorithm[:] = rng.integers(1, 10, n)
    batch.dr_linear_acceleration[:] = rng.normal(0.0, 2.0, (n, 3)).astype(np.float32)
    batch.dr_angular_velocity[:] = rng.normal(0.0, 0.5, (n, 3)).astype(np.float32)
    batch.entity_type[:] = rng.integers(0, 256, (n, 7))
    batch.entity_type[:, 2] = rng.integers(0, 65536, n)  # country is 16 bits
    batch.alternative_entity_type[:] = batch.entity_type[::-1]
    batch.force_id[:] = rng.integers(0, 4, n)
    batch.appearance[:] = rng.integers(0, 2**32, n, dtype=np.uint64).astype(np.uint32)
    batch.capabilities[:] = rng.integers(0, 2**32, n, dtype=np.uint64).astype(np.uint32)
    batch.marking[:] = [b"ent%07d" % i for i in range(n)]
    batch.marking_character_set[:] = 1
    batch.dr_other_parameters[:] = rng.integers(0, 256, (n, 15))
    batch.timestamp[:] = rng.integers(0, 2**31, n, dtype=np.uint64).astype(np.uint32) << 1 | 1
    batch.exercise_id[:] = rng.integers(1, 256, n)
    batch.pdu_status[:] = 0
    return batch


def row_pdu(batch: EntityStateBatch, i: int) -> EntityStatePdu:
    """The scalar codec's record for row ``i``."""
    return EntityStatePdu(
        header=PduHeader(
            exercise_id=int(batch.exercise_id[i]),
            timestamp=int(batch.timestamp[i]),
            pdu_status=int(batch.pdu_status[i]),
        ),
        entity_id=EntityId(*batch.entity_id[i].tolist()),
        force_id=int(batch.force_id[i]),
        entity_type=EntityType(*batch.entity_type[i].tolist()),
        alternative_entity_type=EntityType(*batch.alternative_entity_type[i].tolist()),
        linear_velocity=Vector3Float(*batch.linear_velocity[i].tolist()),
        location=Vector3Double(*batch.location[i].tolist()),
        orientation=EulerAngles(*batch.orientation[i].tolist()),
        appearance=int(batch.appearance[i]),
        dead_reckoning=DeadReckoningParameters(
            int(batch.dr_algorithm[i]),
            batch.dr_other_parameters[i].astype(np.uint8).tobytes(),
            Vector3Float(*batch.dr_linear_acceleration[i].tolist()),
            Vector3Float(*batch.dr_angular_velocity[i].tolist()),
        ),
        marking=EntityMarking(
            int(batch.marking_character_set[i]), batch.marking[i].decode("latin-1")
        ),
        capabilities=int(batch.capabilities[i]),
    )


def opendis_pdu(pdu: EntityStatePdu) -> Any:
    """An opendis EntityStatePdu with the same values (and the fields it leaves unset)."""

    def v3f(v: Vector3Float) -> Any:
        return dis7.Vector3Float(v.x, v.y, v.z)

    dr = pdu.dead_reckoning
    marking = pdu.marking.text.encode("latin-1").ljust(11, b"\0")
    out = dis7.EntityStatePdu(
        entityID=dis7.EntityID(*pdu.entity_id),
        forceId=pdu.force_id,
        entityType=dis7.EntityType(*pdu.entity_type),
        alternativeEntityType=dis7.EntityType(*pdu.alternative_entity_type),
        entityLinearVelocity=v3f(pdu.linear_velocity),
        entityLocation=dis7.Vector3Double(*pdu.location),
        entityOrientation=dis7.EulerAngles(*pdu.orientation),
        entityAppearance=pdu.appearance,
        deadReckoningParameters=dis7.DeadReckoningParameters(
            dr.algorithm,
            list(dr.other_parameters),
            v3f(dr.linear_acceleration),
            v3f(dr.angular_velocity),
        ),
        marking=dis7.EntityMarking(
            pdu.marking.character_set, [b - 256 if b > 127 else b for b in marking]
        ),
        capabilities=pdu.capabilities,
    )
    header = pdu.header
    out.protocolVersion = header.protocol_version
    out.exerciseID = header.exercise_id
    out.pduType = 1
    out.protocolFamily = 1
    out.timestamp = header.timestamp
    out.pduStatus = header.pdu_status
    out.padding = 0
    out.length = ESPDU_SIZE
    return out


def serialize_opendis(pdu: Any) -> bytes:
    buffer = io.BytesIO()
    pdu.serialize(DataOutputStream(buffer))
    return buffer.getvalue()


# --- sanity -------------------------------------------------------------------------------


def sanity_problems(
    batch: EntityStateBatch, pdus: Sequence[EntityStatePdu], theirs: Sequence[Any]
) -> list[str]:
    """Differences between the three codecs on a sample of rows (empty when none)."""
    problems: list[str] = []
    n = len(pdus)
    rows = sorted(set(np.linspace(0, n - 1, min(n, SANITY_SAMPLE)).astype(int).tolist()))
    block = encode_entity_states(batch)
    if len(block) != n * ESPDU_SIZE:
        problems.append(f"batch block is {len(block)} bytes for {n} PDUs")
    decoded = decode_entity_states(block)
    for i in rows:
        ours_batch = block[i * ESPDU_SIZE : (i + 1) * ESPDU_SIZE]
        ours_scalar = encode(pdus[i])
        opendis_bytes = serialize_opendis(theirs[i])
        if not ours_batch == ours_scalar == opendis_bytes:
            problems.append(
                f"row {i}: bytes differ: batch/scalar at offset "
                f"{_first_difference(ours_batch, ours_scalar)}, scalar/opendis at offset "
                f"{_first_difference(ours_scalar, opendis_bytes)}"
            )
            continue
        if decode(ours_scalar) != pdus[i] or row_pdu(decoded, i) != pdus[i]:
            problems.append(f"row {i}: decoded values differ from the input")
        if serialize_opendis(createPdu(ours_scalar)) != ours_scalar:
            problems.append(f"row {i}: opendis does not read back our bytes")
    for name in ("location", "linear_velocity", "orientation", "entity_id", "timestamp"):
        if not np.array_equal(getattr(decoded, name), getattr(batch, name)):
            problems.append(f"batch decode changed column {name}")
    return problems


def _first_difference(a: bytes, b: bytes) -> int | None:
    """The first offset where two byte strings differ (None when equal)."""
    if a == b:
        return None
    return next(
        (i for i, (x, y) in enumerate(zip(a, b, strict=False)) if x != y), min(len(a), len(b))
    )


# --- timing -------------------------------------------------------------------------------


def calls_per_round(function: Callable[[], int], minimum_s: float = MIN_ROUND_S) -> int:
    """How many back-to-back calls make a round last ``minimum_s`` (``timeit.autorange``)."""
    return timeit.Timer(function).autorange()[0] if minimum_s > 0 else 1


def steady_seconds(function: Callable[[], int], rounds: int = 3) -> float:
    """Best per-call time of a few ``timeit`` rounds of at least :data:`MIN_ROUND_S`."""
    number = calls_per_round(function)
    return min(timeit.repeat(function, number=number, repeat=rounds)) / number


def keep_freed_memory() -> bool:
    """Stop glibc handing freed heap back to the kernel (``mallopt``), for every codec alike.

    Each batch call writes 29 MB (the block and the decoded columns). With glibc's default
    thresholds, whether a loop of such calls reuses that memory or gives it back and
    faults it in afresh (0.5 to 0.9 ms per MB on this virtual machine, more than the codec
    itself) flips with the heap's history: measured 13 ms and 23 ms a call for the same
    code. Fixed thresholds make the figure the codec's; the default run is reported too.
    """
    path = ctypes.util.find_library("c")
    if path is None:
        return False
    try:
        mallopt = ctypes.CDLL(path).mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(M_TRIM_THRESHOLD, KEEP_BYTES) and mallopt(M_MMAP_THRESHOLD, MMAP_BYTES))


def timed_rounds(
    phases: dict[str, Callable[[], int]], repeats: int, minimum_s: float = MIN_ROUND_S
) -> tuple[dict[str, list[float]], dict[str, list[float]]]:
    """Seconds per call of each phase, the phases interleaved round by round, and the
    seconds of each round's first call alone (made right after the other phases ran).

    As in ``timeit``, a phase shorter than ``minimum_s`` is called several times a round
    and its time per call is the round's mean. The batch codec's 100,000 PDUs take a few
    milliseconds; a single call after the other codecs churned the heap spends most of
    it on first-touch page faults of the 29 MB it must write (about 0.5 ms per MB on this
    virtual machine), which a server encoding every tick never pays. Both are reported.
    """
    numbers = {name: calls_per_round(function, minimum_s) for name, function in phases.items()}
    times: dict[str, list[float]] = {name: [] for name in phases}
    first: dict[str, list[float]] = {name: [] for name in phases}
    for r in range(repeats):
        for name, function in phases.items():
            gc.collect()
            gc.disable()
            try:
                start = time.perf_counter()
                count = function()
                first[name].append(time.perf_counter() - start)
                start = time.perf_counter()
                for _ in range(numbers[name] - 1):
                    function()
                rest = time.perf_counter() - start
            finally:
                gc.enable()
            calls = numbers[name]
            times[name].append(first[name][-1] if calls == 1 else rest / (calls - 1))
            progress(f"  round {r + 1}/{repeats} {name}: {times[name][-1]:.4f} s a call "
                     f"({count} PDUs, {calls} calls; first {first[name][-1]:.4f} s)")
    return times, first


def run_batch(batch: EntityStateBatch) -> int:
    return len(decode_entity_states(encode_entity_states(batch)))


def run_scalar(pdus: Sequence[EntityStatePdu]) -> int:
    encoded = [encode(pdu) for pdu in pdus]
    return len([decode(data) for data in encoded])


def run_opendis(theirs: Sequence[Any]) -> int:
    encoded: list[bytes] = []
    for pdu in theirs:
        buffer = io.BytesIO()
        pdu.serialize(DataOutputStream(buffer))
        encoded.append(buffer.getvalue())
    return len([createPdu(data) for data in encoded])


# --- report -------------------------------------------------------------------------------


def report(
    metrics: dict[str, float], times: dict[str, list[float]], first: dict[str, list[float]]
) -> dict[str, Any]:
    result: dict[str, Any] = {
        "benchmark": "codec",
        "metrics": metrics,
        "targets": {
            name: {"value": metrics[name], "op": ">=", "target": target}
            for name, target in TARGETS.items()
        },
    }
    rows = [
        ("batch (numpy)", "batch_pdus_per_s", "batch_vs_opendis", times["batch"]),
        ("batch, cold call", "batch_cold_pdus_per_s", "batch_cold_vs_opendis", first["batch"]),
        ("batch, default glibc", "batch_default_malloc_pdus_per_s",
         "batch_default_malloc_vs_opendis", []),
        ("scalar (dve)", "scalar_pdus_per_s", "scalar_vs_opendis", times["scalar"]),
        ("opendis 1.0", "opendis_pdus_per_s", None, times["opendis"]),
    ]
    try:
        from rich.console import Console
        from rich.table import Table
    except ImportError:  # pragma: no cover - rich is a dependency
        print(f"codec benchmark, n = {metrics['n']}")
        for label, key, ratio, _ in rows:
            extra = f"  {metrics[ratio]:.1f}x opendis" if ratio else ""
            print(f"  {label:14s} {metrics[key]:>14,.0f} PDUs/s{extra}")
        return result
    table = Table(title=f"Entity State encode + decode, n = {metrics['n']:,}")
    table.add_column("codec")
    table.add_column("PDUs/s (best round)", justify="right")
    table.add_column("s a call, each round", justify="right")
    table.add_column("vs opendis", justify="right")
    table.add_column("target", justify="right")
    for label, key, ratio, seconds in rows:
        table.add_row(
            label,
            f"{metrics[key]:,.0f}",
            " ".join(f"{t:.4f}" for t in seconds),
            f"{metrics[ratio]:.1f}x" if ratio else "1.0x",
            f">= {TARGETS[ratio]:.0f}x" if ratio in TARGETS else "",
        )
    Console().print(table)
    return result


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help=f"n = {QUICK_N} (seconds)")
    parser.add_argument("--n", type=int, default=None, help=f"PDUs (default {DEFAULT_N})")
    parser.add_argument("--repeats", type=int, default=None, help="repeats (default 5, quick 3)")
    parser.add_argument("--json", type=Path, default=None, help="write the result here")
    args = parser.parse_args(argv)
    n = args.n if args.n is not None else (QUICK_N if args.quick else DEFAULT_N)
    repeats = args.repeats if args.repeats is not None else (3 if args.quick else 5)
    if n < 1 or repeats < 1:
        parser.error("--n and --repeats must be positive")

    progress(f"building {n:,} Entity State PDUs (batch columns, dve records, opendis objects)")
    start = time.perf_counter()
    batch = make_batch(n)
    pdus = [row_pdu(batch, i) for i in range(n)]
    theirs = [opendis_pdu(pdu) for pdu in pdus]
    progress(f"  built in {time.perf_counter() - start:.1f} s")

    progress("sanity: identical bytes from batch, scalar and opendis")
    problems = sanity_problems(batch, pdus, theirs)
    if problems:
        for problem in problems[:10]:
            print(f"SANITY FAILURE: {problem}", file=sys.stderr)
        return 1

    default_malloc = steady_seconds(lambda: run_batch(batch))
    progress(f"batch codec with glibc's default trimming: {default_malloc:.4f} s a call")
    tuned = keep_freed_memory()
    progress("glibc keeps freed memory for the timed rounds" if tuned
             else "allocator not tunable here (not glibc): rounds run with its defaults")
    times, first = timed_rounds(
        {
            "batch": lambda: run_batch(batch),
            "scalar": lambda: run_scalar(pdus),
            "opendis": lambda: run_opendis(theirs),
        },
        repeats,
    )
    rates = {name: n / min(values) for name, values in times.items()}
    medians = {name: n / statistics.median(values) for name, values in times.items()}
    metrics: dict[str, float] = {
        "batch_pdus_per_s_median": medians["batch"],
        "scalar_pdus_per_s_median": medians["scalar"],
        "opendis_pdus_per_s_median": medians["opendis"],
        "batch_pdus_per_s": rates["batch"],
        "scalar_pdus_per_s": rates["scalar"],
        "opendis_pdus_per_s": rates["opendis"],
        "batch_vs_opendis": rates["batch"] / rates["opendis"],
        "scalar_vs_opendis": rates["scalar"] / rates["opendis"],
        "batch_default_malloc_pdus_per_s": n / default_malloc,
        "batch_default_malloc_vs_opendis": (n / default_malloc) / rates["opendis"],
        "allocator_keeps_freed_memory": float(tuned),
        "batch_cold_pdus_per_s": n / min(first["batch"]),
        "batch_cold_vs_opendis": (n / min(first["batch"])) / rates["opendis"],
        "n": n,
    }
    result = report(metrics, times, first)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
        progress(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
