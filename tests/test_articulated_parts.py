"""An avatar's head on the wire: two Articulated Part records (IEEE 1278.1-2012 §6.2.94.2)
behind its Entity State PDU, written by the batch codec byte for byte as the scalar codec
writes the same records, read back from the scalar codec's Variable Parameters, and read by
Wireshark as articulation parameters."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from test_batch import batches, row_pdu

from dve.protocol.batch import (
    ESPDU_SIZE,
    EntityStateBatch,
    bundle_entity_states,
    encode_entity_states,
    entity_state_offsets,
)
from dve.protocol.bundle import unbundle
from dve.protocol.codec import decode, encode
from dve.protocol.pcap import write_pcap
from dve.protocol.pdus import EntityStatePdu
from dve.protocol.records import (
    ARTICULATED_PART,
    AZIMUTH,
    HEAD_CLASS,
    HEAD_ELEVATION,
    HEAD_ROTATION,
    ArticulatedPart,
    VariableParameter,
    head_articulation,
)

TSHARK = shutil.which("tshark")
angles = st.floats(-3.0, 3.0, width=32)


@st.composite
def headed_batches(draw: Any) -> EntityStateBatch:
    batch = draw(batches())
    n = len(batch)
    batch.has_head = draw(hnp.arrays(bool, n))
    batch.head = draw(hnp.arrays(np.float32, (n, 2), elements=angles))
    batch.head_change = draw(hnp.arrays(np.uint8, n))
    return batch


def _head_parameters(batch: EntityStateBatch, i: int) -> tuple[VariableParameter, ...]:
    if not batch.has_head[i]:
        return ()
    change = int(batch.head_change[i])
    return tuple(ArticulatedPart(change, 0, kind, float(value)).parameter()
                 for kind, value in zip((HEAD_ELEVATION, HEAD_ROTATION), batch.head[i],
                                        strict=True))


@given(headed_batches())
def test_headed_rows_are_the_scalar_codecs_bytes_and_read_back(batch: EntityStateBatch) -> None:
    block = encode_entity_states(batch)
    at = entity_state_offsets(batch)
    assert at[-1] == len(block) == ESPDU_SIZE * len(batch) + 32 * int(batch.has_head.sum())
    for i in range(len(batch)):
        parameters = _head_parameters(batch, i)
        scalar = row_pdu(batch, i).replace(variable_parameters=parameters)
        assert bytes(block[at[i]:at[i + 1]]) == encode(scalar)
        pdu = decode(bytes(block[at[i]:at[i + 1]]))
        assert isinstance(pdu, EntityStatePdu)
        head = head_articulation(pdu.variable_parameters)
        if batch.has_head[i]:
            assert head is not None
            assert head[0] == batch.head[i, 0] and head[1] == batch.head[i, 1]
            assert head[2] == batch.head_change[i]
        else:
            assert head is None


@given(headed_batches(), st.integers(200, 1400))
def test_datagrams_hold_whole_pdus_in_order(batch: EntityStateBatch, size: int) -> None:
    block = encode_entity_states(batch)
    datagrams = bundle_entity_states(block, entity_state_offsets(batch), size)
    assert b"".join(datagrams) == bytes(block)
    parts = [decode(part) for d in datagrams for part in unbundle(d)]
    assert [p.entity_id for p in parts] == [row_pdu(batch, i).entity_id
                                           for i in range(len(batch))]
    assert all(len(d) <= size or len(unbundle(d)) == 1 for d in datagrams)


def test_the_head_record_layout_is_dis() -> None:
    data = ArticulatedPart(3, 0, HEAD_ELEVATION, 0.5).parameter()
    wire = bytes([data.record_type]) + data.data
    assert wire == (bytes([ARTICULATED_PART, 3]) + (0).to_bytes(2, "big")
                    + (HEAD_CLASS + 13).to_bytes(4, "big") + np.float32(0.5).byteswap().tobytes()
                    + bytes(4))


def test_other_tools_parts_are_not_a_head() -> None:
    turret_azimuth = ArticulatedPart(0, 0, HEAD_CLASS + AZIMUTH, 1.0).parameter()
    gun_on_turret = ArticulatedPart(0, 1, HEAD_ELEVATION, 0.2).parameter()
    attached = VariableParameter(1, bytes(15))
    assert head_articulation((turret_azimuth, gun_on_turret, attached)) is None
    assert head_articulation(()) is None


@pytest.mark.skipif(TSHARK is None, reason="tshark is not installed")
def test_wireshark_reads_the_head_as_articulation_parameters(tmp_path: Path) -> None:
    batch = EntityStateBatch.zeros(2)
    batch.entity_id[:] = ((1, 1, 7), (1, 1, 8))
    batch.has_head[1], batch.head[1], batch.head_change[1] = True, (0.5, -0.25), 4
    block, at = encode_entity_states(batch), entity_state_offsets(batch)
    capture = tmp_path / "head.pcap"
    capture.write_bytes(write_pcap([(1.0 + i, bytes(block[at[i]:at[i + 1]])) for i in range(2)]))
    fields = ["dis.pdu_length", "dis.num_articulation_params", "dis.variable_parameter_type",
              "dis.vp.change", "dis.vp.part_attached_to_id", "dis.vp.artic_param_type",
              "dis.vp.parameter_value", "_ws.expert"]
    args = [TSHARK, "-r", str(capture), "-T", "fields", "-E", "separator=|", "-E", "occurrence=a",
            "-E", "aggregator=,"]
    for field in fields:
        args += ["-e", field]
    done = subprocess.run(args, capture_output=True, text=True, timeout=60, check=True)
    plain, headed = (line.split("|") for line in done.stdout.splitlines())
    assert plain[:2] == ["144", "0"]
    length, count, kinds, changes, attached, types, values, expert = headed
    assert (length, count, kinds, changes, attached) == ("176", "2", "0,0", "4,4", "0,0")
    assert types == f"{HEAD_ELEVATION},{HEAD_ROTATION}"
    assert [float(v) for v in values.split(",")] == [0.5, -0.25]
    assert not expert  # not malformed
