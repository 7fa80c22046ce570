"""A bounded, seeded fuzz test of the receive path: only ProtocolError may ever escape.

At least 100,000 datagrams (mutations of valid PDUs of every type and of bundles, random
msgpack bodies, pure random bytes) go through ``decode_datagram`` and ``decode``. The
seed is fixed, so a failure reproduces; the report names the mutator and the bytes.
"""

from __future__ import annotations

import math
import random
import struct
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import msgpack
import pytest

from dve.protocol import errors
from dve.protocol.bundle import bundle
from dve.protocol.codec import decode, decode_datagram, encode
from dve.protocol.emission_records import (
    BeamData,
    EEFundamentalParameterData,
    EmissionSystem,
    EmitterBeam,
    EmitterSystem,
    IffLayer,
    TrackJamData,
)
from dve.protocol.extension import (
    EXTENSION_PDUS,
    ForceFeedbackPdu,
    GroupPlan,
    HapticStatePdu,
    HeartbeatPdu,
    InterestPdu,
    JoinPdu,
    LeavePdu,
    MediumInterest,
    NackPdu,
    TrackerSensor,
    TrackerStatePdu,
    WelcomePdu,
)
from dve.protocol.header import HEADER, HEADER_SIZE, MAX_PDU_SIZE, PduHeader
from dve.protocol.pdus import (
    STANDARD_PDUS,
    AcknowledgePdu,
    CollisionPdu,
    CreateEntityPdu,
    DataPdu,
    EntityStatePdu,
    RemoveEntityPdu,
    SetDataPdu,
    SignalPdu,
    StartResumePdu,
    StopFreezePdu,
    TransferOwnershipPdu,
)
from dve.protocol.pdus_emission import DesignatorPdu, ElectromagneticEmissionPdu, IffPdu
from dve.protocol.pdus_entity_update import EntityStateUpdatePdu
from dve.protocol.pdus_radio import ReceiverPdu, TransmitterPdu
from dve.protocol.pdus_simman import (
    ActionRequestPdu,
    ActionResponsePdu,
    CommentPdu,
    DataQueryPdu,
    EventReportPdu,
)
from dve.protocol.pdus_warfare import DetonationPdu, FirePdu
from dve.protocol.records import (
    ClockTime,
    DeadReckoningParameters,
    EntityId,
    EntityMarking,
    EntityType,
    EulerAngles,
    EventId,
    FixedDatum,
    RecordSet,
    VariableDatum,
    VariableParameter,
    VariableRecord,
    Vector3Double,
    Vector3Float,
)

pytestmark = pytest.mark.slow

SEED = 20240611
N_DATAGRAMS = 110_000
#: Generous bound for a slow 2-core machine; it takes a few seconds on a normal one.
TIME_LIMIT_S = 30.0

DECODE_ERRORS = {
    errors.TruncatedPdu,
    errors.LengthMismatch,
    errors.BadVersion,
    errors.UnknownPduType,
    errors.NonFiniteValue,
    errors.OversizeMessage,
    errors.SchemaMismatch,
    errors.BadBundle,
}


# --- a corpus of valid PDUs ---------------------------------------------------------------


def _f32(rng: random.Random) -> float:
    return struct.unpack(">f", struct.pack(">f", rng.uniform(-1e6, 1e6)))[0]


def _id(rng: random.Random) -> EntityId:
    return EntityId(rng.randrange(65536), rng.randrange(65536), rng.randrange(65536))


def _v3f(rng: random.Random) -> Vector3Float:
    return Vector3Float(_f32(rng), _f32(rng), _f32(rng))


def _bits(rng: random.Random, max_bytes: int) -> tuple[bytes, int]:
    size = rng.randrange(max_bytes + 1)
    return rng.randbytes(size), 8 * size - (rng.randrange(8) if size else 0)


def _header(rng: random.Random) -> PduHeader:
    return PduHeader(
        protocol_version=rng.choice([6, 7]),
        exercise_id=rng.randrange(256),
        timestamp=rng.randrange(2**32),
        pdu_status=rng.randrange(256),
    )


def _warfare_emission_radio_pdus(rng: random.Random) -> list[Any]:
    """Fire, Detonation, Electromagnetic Emission (systems > beams > targets), Designator,
    Transmitter (with its three variable parts), Receiver and IFF (with layers)."""
    beams = [
        EmitterBeam(
            beam_number=rng.randrange(256),
            fundamental_parameter_data=EEFundamentalParameterData(*(_f32(rng) for _ in range(5))),
            beam_data=BeamData(*(_f32(rng) for _ in range(5))),
            beam_status=rng.randrange(2),
            track_jam_data=tuple(
                TrackJamData(_id(rng), rng.randrange(256), rng.randrange(256))
                for _ in range(rng.randrange(3))
            ),
        )
        for _ in range(rng.randrange(3))
    ]
    layers = [IffLayer(n, rng.randrange(256), rng.randbytes(rng.randrange(12))) for n in (2, 3)]
    return [
        FirePdu(header=_header(rng), firing_entity_id=_id(rng), range=_f32(rng)),
        DetonationPdu(
            header=_header(rng),
            source_entity_id=_id(rng),
            location_in_entity_coordinates=_v3f(rng),
            variable_parameters=[
                VariableParameter(rng.randrange(256), rng.randbytes(15))
                for _ in range(rng.choice([0, 1, 3]))
            ],
        ),
        ElectromagneticEmissionPdu(
            header=_header(rng),
            emitting_entity_id=_id(rng),
            systems=[EmissionSystem(EmitterSystem(rng.randrange(65536)), _v3f(rng), tuple(beams))]
            * rng.randrange(3),
        ),
        DesignatorPdu(header=_header(rng), designator_power=_f32(rng), designator_code=7),
        TransmitterPdu(
            header=_header(rng),
            radio_reference_id=_id(rng),
            frequency=rng.randrange(2**64),
            modulation_parameters=rng.randbytes(rng.choice([0, 8, 16])),
            antenna_pattern=rng.randbytes(rng.choice([0, 40])),
            variable_transmitter_parameters=[
                VariableRecord(rng.randrange(2**32), rng.randbytes(rng.randrange(20)))
                for _ in range(rng.randrange(3))
            ],
        ),
        ReceiverPdu(header=_header(rng), received_power=_f32(rng)),
        IffPdu(header=_header(rng), emitting_entity_id=_id(rng), layers=layers[: rng.randrange(3)]),
    ]


def standard_pdus(rng: random.Random) -> list[bytes]:
    """Encoded PDUs of every standard type, with and without variable parts."""
    out: list[bytes] = []
    for _ in range(6):
        ids = {"header": _header(rng), "originating_id": _id(rng), "receiving_id": _id(rng)}
        clock = ClockTime(rng.randrange(-(2**31), 2**31), rng.randrange(2**32))
        datums = {
            "fixed_datums": [
                FixedDatum(rng.randrange(2**32), rng.randrange(2**32))
                for _ in range(rng.randrange(4))
            ],
            "variable_datums": [
                VariableDatum(rng.randrange(2**32), *_bits(rng, 20))
                for _ in range(rng.randrange(4))
            ],
        }
        value, bits = _bits(rng, 30)
        pdus = [
            EntityStatePdu(
                header=_header(rng),
                entity_id=_id(rng),
                force_id=rng.randrange(256),
                entity_type=EntityType(*(rng.randrange(256) for _ in range(7))),
                linear_velocity=_v3f(rng),
                location=Vector3Double(rng.uniform(-1e7, 1e7), rng.uniform(-1e7, 1e7), 0.5),
                orientation=EulerAngles(_f32(rng), _f32(rng), _f32(rng)),
                appearance=rng.randrange(2**32),
                dead_reckoning=DeadReckoningParameters(
                    rng.randrange(256), rng.randbytes(15), _v3f(rng), _v3f(rng)
                ),
                marking=EntityMarking(1, "".join(rng.choices("ABCxyz019 -", k=rng.randrange(12)))),
                capabilities=rng.randrange(2**32),
                variable_parameters=[
                    VariableParameter(rng.randrange(256), rng.randbytes(15))
                    for _ in range(rng.choice([0, 0, 1, 3]))
                ],
            ),
            CollisionPdu(
                header=_header(rng),
                issuing_entity_id=_id(rng),
                colliding_entity_id=_id(rng),
                event_id=EventId(*_id(rng)),
                collision_type=rng.randrange(256),
                velocity=_v3f(rng),
                mass=_f32(rng),
                location=_v3f(rng),
            ),
            CreateEntityPdu(**ids, request_id=rng.randrange(2**32)),
            RemoveEntityPdu(**ids, request_id=rng.randrange(2**32)),
            StartResumePdu(**ids, real_world_time=clock, simulation_time=clock, request_id=1),
            StopFreezePdu(**ids, real_world_time=clock, reason=2, frozen_behavior=1, request_id=3),
            AcknowledgePdu(**ids, acknowledge_flag=1, response_flag=2, request_id=4),
            SetDataPdu(**ids, request_id=5, **datums),
            DataPdu(**ids, request_id=6, **datums),
            ActionRequestPdu(**ids, request_id=8, action_id=rng.randrange(2**32), **datums),
            ActionResponsePdu(**ids, request_id=8, request_status=rng.randrange(9), **datums),
            DataQueryPdu(
                **ids,
                request_id=9,
                time_interval=rng.randrange(2**32),
                fixed_datum_ids=[rng.randrange(2**32) for _ in range(rng.randrange(4))],
                variable_datum_ids=[rng.randrange(2**32) for _ in range(rng.randrange(4))],
            ),
            EventReportPdu(**ids, event_type=rng.randrange(2**32), **datums),
            CommentPdu(**ids, **datums),
            EntityStateUpdatePdu(
                header=_header(rng),
                entity_id=_id(rng),
                linear_velocity=_v3f(rng),
                location=Vector3Double(rng.uniform(-1e7, 1e7), rng.uniform(-1e7, 1e7), 0.5),
                orientation=EulerAngles(_f32(rng), _f32(rng), _f32(rng)),
                appearance=rng.randrange(2**32),
                variable_parameters=[
                    VariableParameter(rng.randrange(256), rng.randbytes(15))
                    for _ in range(rng.choice([0, 1, 3]))
                ],
            ),
            SignalPdu(
                header=_header(rng),
                entity_id=_id(rng),
                radio_number=rng.randrange(65536),
                encoding_scheme=rng.randrange(65536),
                sample_rate=rng.randrange(2**32),
                samples=rng.randrange(65536),
                data=value,
                data_length=bits,
            ),
            TransferOwnershipPdu(
                **ids,
                request_id=7,
                transfer_entity_id=_id(rng),
                record_sets=[
                    RecordSet(1, 2, length, count, rng.randbytes((length * count + 7) // 8))
                    for length, count in [(rng.randrange(70), rng.randrange(5))] * rng.randrange(3)
                ],
            ),
            *_warfare_emission_radio_pdus(rng),
        ]
        out.extend(encode(p) for p in pdus)
    assert {data[2] for data in out} == set(STANDARD_PDUS)
    return out


def extension_pdus() -> list[bytes]:
    eid = EntityId(1, 2, 3)
    sensor = TrackerSensor(1, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0), 0.5, (0.1, 0.2, 0.3))
    pdus = [
        JoinPdu(client_name="fuzz", nonce=2**63, capabilities=("haptic", "tracker")),
        WelcomePdu(
            nonce=1,
            session_token=b"\x00" * 16,
            site=1,
            application=2,
            avatar=eid,
            group_plan=GroupPlan(50.0, "239.2.0.0", 64, 3000),
            world_hash="f" * 64,
            world_url="file:///world.x3d",
            simulation_time=12.5,
            heartbeat_interval=5.0,
            timeout=12.0,
        ),
        LeavePdu(session_token=b"tok", reason="bye"),
        HeartbeatPdu(session_token=b"tok", sequence=99, sent_time=1.25),
        InterestPdu(
            entity_id=eid, media=(MediumInterest("sight", 100, 50, 80, 0.7),), cells=(1, 2, 3)
        ),
        TrackerStatePdu(
            entity_id=eid, sensors=(sensor, sensor), buttons=(True, False), analog=(0.5,)
        ),
        HapticStatePdu(
            entity_id=eid,
            tool_position=(0, 0, 0),
            tool_orientation=(0, 0, 0, 1),
            tool_velocity=(1, 0, 0),
            commanded_force=(0, 0, 2),
            timestamp=0.001,
            buttons=(True,),
        ),
        ForceFeedbackPdu(
            entity_id=eid,
            force=(0, 0, 1),
            contact_point=(1, 1, 1),
            contact_normal=(0, 0, 1),
            stiffness=700.0,
            damping=1.0,
            timestamp=0.002,
        ),
        NackPdu(channel=3, ranges=((1, 5), (9, 9))),
    ]
    out = [encode(p) for p in pdus]
    assert {data[2] for data in out} <= set(EXTENSION_PDUS)  # random bodies cover the rest
    return out


# --- random msgpack values --------------------------------------------------------------------

FIELD_NAMES = sorted(
    {"v", "header"}
    | {name for cls in EXTENSION_PDUS.values() for name in cls.__dataclass_fields__}
    | {"sensor", "position", "orientation", "medium", "aura", "site", "cell_size", "port"}
)


def random_value(rng: random.Random, depth: int = 0) -> Any:
    kind = rng.randrange(12 if depth < 4 else 8)
    if kind == 0:
        return None
    if kind == 1:
        return rng.random() < 0.5
    if kind == 2:
        return rng.choice([0, 1, -1, 255, 2**16, 2**32, 2**63 - 1, -(2**63), 2**64 - 1])
    if kind == 3:
        return rng.randrange(-(2**40), 2**40)
    if kind == 4:
        return rng.choice([0.0, -0.0, 1.5, math.nan, math.inf, -math.inf, 1e308, 5e-324])
    if kind == 5:
        return "".join(chr(rng.choice([rng.randrange(32, 127), rng.randrange(0x100, 0xD000)]))
                       for _ in range(rng.randrange(8)))  # fmt: skip
    if kind == 6:
        return rng.randbytes(rng.randrange(20))
    if kind == 7:
        return msgpack.ExtType(rng.randrange(128), rng.randbytes(rng.randrange(10)))
    if kind in (8, 9):
        return [random_value(rng, depth + 1) for _ in range(rng.randrange(6))]
    return {
        (
            rng.choice(FIELD_NAMES) if rng.random() < 0.8 else _packable_key(random_value(rng, 4))
        ): random_value(rng, depth + 1)
        for _ in range(rng.randrange(6))
    }


def _packable_key(value: Any) -> Any:
    return value if isinstance(value, str | bytes | int | float | bool | type(None)) else str(value)


def random_body(rng: random.Random, corpus_ext: list[bytes]) -> bytes:
    """A msgpack body: random, or a real body with one field changed, added or removed."""
    choice = rng.randrange(5)
    if choice == 0:
        value: Any = random_value(rng)
    elif choice == 1:
        return rng.choice([b"\x91" * rng.randrange(500, 3000) + b"\xc0", b"\xdd\xff\xff\xff\xff"])
    else:
        value = msgpack.unpackb(rng.choice(corpus_ext)[HEADER_SIZE:], raw=False)
        keys = list(value)
        if choice == 2:
            value[rng.choice(keys)] = random_value(rng)
        elif choice == 3:
            del value[rng.choice(keys)]
        else:
            value[rng.choice([*FIELD_NAMES, "evil"])] = random_value(rng)
    if isinstance(value, dict):
        value = {_packable_key(k): v for k, v in value.items()}
    try:
        return msgpack.packb(value, use_bin_type=True)
    except (ValueError, TypeError, OverflowError):
        return b"\xc1"


def with_header(rng: random.Random, body: bytes, pdu_type: int | None = None) -> bytes:
    if pdu_type is None:
        pdu_type = rng.choice([*EXTENSION_PDUS, 169, 170, 255, 1, 26])
    family = 150 if rng.random() < 0.9 else rng.randrange(256)
    length = HEADER_SIZE + len(body)
    if length > 0xFFFF or rng.random() < 0.05:
        length = rng.randrange(65536)
    return HEADER.pack(7, 1, pdu_type, family, 0, length, 0, 0) + body


# --- mutators ---------------------------------------------------------------------------------

Mutator = Callable[[random.Random, bytes], bytes]


def bit_flips(rng: random.Random, data: bytes) -> bytes:
    out = bytearray(data)
    for _ in range(rng.randrange(1, 9)):
        if out:
            out[rng.randrange(len(out))] ^= 1 << rng.randrange(8)
    return bytes(out)


def byte_sets(rng: random.Random, data: bytes) -> bytes:
    out = bytearray(data)
    for _ in range(rng.randrange(1, 5)):
        if out:
            out[rng.randrange(len(out))] = rng.randrange(256)
    return bytes(out)


def truncation(rng: random.Random, data: bytes) -> bytes:
    return data[: rng.randrange(len(data) + 1)]


def truncation_fixed_length(rng: random.Random, data: bytes) -> bytes:
    if len(data) <= HEADER_SIZE:
        return data
    cut = data[: rng.randrange(HEADER_SIZE, len(data) + 1)]
    return set_length(cut, len(cut))


def extension(rng: random.Random, data: bytes) -> bytes:
    extra = rng.randbytes(rng.choice([1, 2, 4, 8, 16, rng.randrange(1, 200)]))
    out = data + extra
    return set_length(out, len(out)) if rng.random() < 0.5 else out


def random_length(rng: random.Random, data: bytes) -> bytes:
    n = len(data)
    length = rng.choice(
        [0, 1, 11, 12, n - 1, n + 1, n - 16, n + 16, rng.randrange(65536), rng.randrange(n + 40)]
    )
    return set_length(data, length % 65536)


def header_bytes(rng: random.Random, data: bytes) -> bytes:
    out = bytearray(data)
    slot = rng.choice([0, 2, 3, 0, 2])
    interesting = {
        0: [0, 5, 6, 7, 8, 255, rng.randrange(256)],
        2: [*STANDARD_PDUS, *EXTENSION_PDUS, 0, 2, 72, 129, 169, 200, 255, rng.randrange(256)],
        3: [0, 1, 4, 5, 7, 150, 255, rng.randrange(256)],
    }[slot]
    if slot < len(out):
        out[slot] = rng.choice(interesting)
    return bytes(out)


def count_fields(rng: random.Random, data: bytes) -> bytes:
    """Overwrite the bytes where some PDU type keeps a count or bit length."""
    out = bytearray(data)
    offset = rng.choice([19, 28, 29, 32, 35, 36, 39, 52, 54])
    if offset < len(out):
        out[offset] = rng.choice([0, 1, 2, 3, 0x7F, 0xFF, rng.randrange(256)])
    return bytes(out)


def non_finite(rng: random.Random, data: bytes) -> bytes:
    size = rng.choice([4, 8])
    if len(data) < HEADER_SIZE + size:
        return data
    offset = rng.randrange(12, len(data) - size + 1) & ~(size - 1)
    value = rng.choice([math.nan, math.inf, -math.inf])
    raw = struct.pack(">f" if size == 4 else ">d", value)
    return data[:offset] + raw + data[offset + size :]


def splice(rng: random.Random, data: bytes, other: bytes) -> bytes:
    return data[: rng.randrange(len(data) + 1)] + other[rng.randrange(len(other) + 1) :]


def set_length(data: bytes, length: int) -> bytes:
    if len(data) < 10:
        return data
    return data[:8] + struct.pack(">H", length) + data[10:]


MUTATORS: list[Mutator] = [
    bit_flips,
    byte_sets,
    truncation,
    truncation_fixed_length,
    extension,
    random_length,
    header_bytes,
    count_fields,
    non_finite,
]


# --- the test ---------------------------------------------------------------------------------


def datagrams(rng: random.Random, n: int) -> Any:
    """Yield (source, datagram) pairs."""
    standard = standard_pdus(rng)
    ext = extension_pdus()
    singles = standard + ext
    bundles = [b"".join(rng.sample(singles, rng.randrange(2, 6))) for _ in range(30)] + bundle(
        standard, max_size=1400
    )
    bundles = [b for b in bundles if len(b) <= MAX_PDU_SIZE]
    for i in range(n):
        roll = rng.random()
        if roll < 0.04:
            yield "valid", rng.choice(singles + bundles)
        elif roll < 0.12:
            yield "msgpack", with_header(rng, random_body(rng, ext))
        elif roll < 0.16:
            size = rng.choice([rng.randrange(40), rng.randrange(200), rng.randrange(9000)])
            yield "random", rng.randbytes(size)
        elif roll < 0.20:
            body = rng.randbytes(rng.randrange(300))
            pdu_type = rng.choice([*STANDARD_PDUS, *EXTENSION_PDUS, rng.randrange(256)])
            yield "random-body", with_header(rng, body, pdu_type)
        elif roll < 0.24:
            yield "splice", splice(rng, rng.choice(singles + bundles), rng.choice(singles))
        else:
            source = rng.choice(bundles) if i % 4 == 0 else rng.choice(singles)
            mutator = MUTATORS[i % len(MUTATORS)]
            data = mutator(rng, source)
            if rng.random() < 0.15:
                data = MUTATORS[rng.randrange(len(MUTATORS))](rng, data)
            yield mutator.__name__ + ("-bundle" if i % 4 == 0 else ""), data


def _check_decoded(pdus: list[Any]) -> None:
    """A PDU that decoded can be shown, re-encoded, and decodes to itself again."""
    for pdu in pdus:
        repr(pdu)
        assert decode(encode(pdu)) == pdu


def test_only_protocol_errors_escape() -> None:
    rng = random.Random(SEED)
    outcomes: Counter[str] = Counter()
    sources: Counter[str] = Counter()
    failures: list[str] = []
    total = 0
    start = time.perf_counter()
    for source, data in datagrams(rng, N_DATAGRAMS):
        sources[source] += 1
        for name, function in (("decode", decode), ("decode_datagram", decode_datagram)):
            try:
                result = function(data)
            except errors.ProtocolError as exc:
                outcomes[type(exc).__name__] += 1
                continue
            except Exception as exc:  # the bug this test exists to find
                if len(failures) < 5:
                    failures.append(f"{name} on {source} {data[:64].hex()}...: {exc!r}")
                outcomes["NOT A PROTOCOL ERROR"] += 1
                continue
            outcomes["ok"] += 1
            try:
                _check_decoded(result if isinstance(result, list) else [result])
            except Exception as exc:
                if len(failures) < 5:
                    failures.append(f"re-encoding {source} {data[:64].hex()}: {exc!r}")
        total += 1
    elapsed = time.perf_counter() - start
    print(f"fuzz: {total} datagrams in {elapsed:.1f} s; {dict(outcomes)}; {dict(sources)}")
    assert not failures, "\n".join(failures)
    assert total >= 100_000
    assert {name for name in outcomes if name != "ok"} >= {c.__name__ for c in DECODE_ERRORS}
    assert outcomes["ok"] > 1000  # valid and harmlessly mutated datagrams were decoded
    assert all(sources[m.__name__] > 1000 for m in MUTATORS)
    assert elapsed < TIME_LIMIT_S


def test_corpus_is_valid() -> None:
    rng = random.Random(SEED)
    for data in standard_pdus(rng) + extension_pdus():
        pdu = decode(data)
        assert encode(pdu) == data
        assert decode_datagram(data) == [pdu]
