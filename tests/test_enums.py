"""The SISO-REF-010 enumerations dve uses carry the standard's values, and dve sends them.

The expected numbers are written out from SISO-REF-010 (table UID in each test's name), not
read back from :mod:`dve.protocol.enums`, so a wrong value there fails here.
"""

from __future__ import annotations

import numpy as np
import pytest

from dve.client.chat import TEXT_ENCODING
from dve.client.sessions.standin_server import STOP_REASON_RESTART
from dve.protocol import enums
from dve.protocol.enums import (
    AcknowledgeFlag,
    AcknowledgeResponseFlag,
    CollisionType,
    DeadReckoningAlgorithm,
    EntityKind,
    SignalEncodingClass,
    StopFreezeReason,
    TransferRole,
    TransferType,
    encoding_scheme,
)
from dve.server.entities import EntityTable, Identity
from dve.sim import BodyKind, load_default_world
from dve.sim.dead_reckoning.models import DRAlgorithm


def _values(enum: type) -> dict[str, int]:
    return {member.name: int(member) for member in enum}


def test_uid7_entity_kind() -> None:
    assert _values(EntityKind) == {
        "OTHER": 0, "PLATFORM": 1, "MUNITION": 2, "LIFE_FORM": 3, "ENVIRONMENTAL": 4,
        "CULTURAL_FEATURE": 5, "SUPPLY": 6, "RADIO": 7, "EXPENDABLE": 8, "SENSOR_EMITTER": 9}


def test_uid6_force_id_uid8_platform_domain_uid29_country() -> None:
    assert _values(enums.ForceId) == {"OTHER": 0, "FRIENDLY": 1, "OPPOSING": 2, "NEUTRAL": 3}
    assert _values(enums.PlatformDomain) == {
        "OTHER": 0, "LAND": 1, "AIR": 2, "SURFACE": 3, "SUBSURFACE": 4, "SPACE": 5}
    assert _values(enums.Country) == {"OTHER": 0}


def test_uid3_protocol_version() -> None:
    assert [int(v) for v in enums.ProtocolVersion] == [0, 1, 2, 3, 4, 5, 6, 7]
    assert enums.ProtocolVersion.IEEE_1278_1993 == 2
    assert enums.ProtocolVersion.DIS_APPLICATIONS_2_0_4 == 4
    assert enums.ProtocolVersion.IEEE_1278_1_1995 == 5
    assert enums.ProtocolVersion.IEEE_1278_1A_1998 == 6
    assert enums.ProtocolVersion.IEEE_1278_1_2012 == 7


def test_uid44_dead_reckoning_algorithm_is_the_simulations_own() -> None:
    assert _values(DeadReckoningAlgorithm) == {
        "OTHER": 0, "STATIC": 1, "FPW": 2, "RPW": 3, "RVW": 4, "FVW": 5,
        "FPB": 6, "RPB": 7, "RVB": 8, "FVB": 9}
    assert DRAlgorithm is DeadReckoningAlgorithm  # one table, not two copies


def test_uid67_stop_freeze_reason() -> None:
    assert _values(StopFreezeReason) == {
        "OTHER": 0, "RECESS": 1, "TERMINATION": 2, "SYSTEM_FAILURE": 3,
        "SECURITY_VIOLATION": 4, "ENTITY_RECONSTITUTION": 5, "STOP_FOR_RESET": 6,
        "STOP_FOR_RESTART": 7, "ABORT_TRAINING_RETURN_TO_TACTICAL_OPERATIONS": 8}
    assert STOP_REASON_RESTART == 1  # the replay's jump is announced as a recess


def test_uid69_70_acknowledge() -> None:
    assert _values(AcknowledgeFlag) == {
        "CREATE_ENTITY": 1, "REMOVE_ENTITY": 2, "START_RESUME": 3, "STOP_FREEZE": 4,
        "TRANSFER_OWNERSHIP": 5}
    assert _values(AcknowledgeResponseFlag) == {
        "OTHER": 0, "ABLE_TO_COMPLY": 1, "UNABLE_TO_COMPLY": 2, "PENDING_OPERATOR_ACTION": 3}


def test_uid189_collision_type() -> None:
    assert _values(CollisionType) == {"INELASTIC": 0, "ELASTIC": 1,
                                      "BOOM_NOZZLE_HAS_CLEARED": 55}


def test_uid224_transfer_type_and_dves_roles() -> None:
    assert _values(TransferType) == {
        "OTHER": 0, "PUSH_TRANSFER_ENTITY": 1, "AUTOMATIC_PULL_TRANSFER_ENTITY": 2,
        "PUSH_TRANSFER_ENVIRONMENTAL_PROCESS": 4,
        "AUTOMATIC_PULL_TRANSFER_ENVIRONMENTAL_PROCESS": 5, "CANCEL_TRANSFER": 7,
        "MANUAL_PULL_TRANSFER_ENTITY": 8, "MANUAL_PULL_TRANSFER_ENVIRONMENTAL_PROCESS": 9,
        "REMOVE_ENTITY": 10}
    # a request pulls, a release and the server's announcement push; 3 is "not used"
    assert (TransferRole.REQUEST, TransferRole.RELEASE, TransferRole.ANNOUNCE) == (2, 1, 1)


def test_uid270_signal_encoding_class_and_the_chat_scheme() -> None:
    assert _values(SignalEncodingClass) == {
        "ENCODED_AUDIO": 0, "RAW_BINARY_DATA": 1, "APPLICATION_SPECIFIC_DATA": 2,
        "DATABASE_INDEX": 3}
    assert TEXT_ENCODING == 0x4000
    assert encoding_scheme(SignalEncodingClass.DATABASE_INDEX, 5) == 0xC005
    with pytest.raises(ValueError, match="14 bits"):
        encoding_scheme(SignalEncodingClass.ENCODED_AUDIO, 1 << 14)


def test_the_worlds_static_geometry_goes_out_as_a_cultural_feature() -> None:
    world = load_default_world().world
    table = EntityTable(world, Identity(1, 1, 1))
    rows = np.arange(world.count)
    batch = table.batch(rows, table.current_state(rows))
    kinds = batch.entity_type[:, 0]
    static = world.kind[rows] == BodyKind.STATIC
    assert static.any()
    assert set(kinds[static].tolist()) == {EntityKind.CULTURAL_FEATURE}
    assert set(kinds[~static].tolist()) == {EntityKind.PLATFORM}
    assert set(batch.dr_algorithm[static].tolist()) == {DeadReckoningAlgorithm.STATIC}
