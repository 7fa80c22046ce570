"""BVH motion capture: the hierarchy, the channels, and world poses of chosen joints.

A BVH file is a joint tree (``ROOT``/``JOINT`` with ``OFFSET`` and ``CHANNELS``, ``End
Site`` leaves) followed by ``MOTION``: a frame count, the frame time and one line of
channel values per frame. Rotation channels apply in the order listed (intrinsic), in
degrees. Forward kinematics runs once at load, vectorized over all frames (the loop is over
the joints of the skeleton), so playback is a table lookup and a blend.

BVH is Y-up by convention; dve is Z-up, so positions are turned +90° about X and
orientations re-expressed in the turned axes, unless the file is declared Z-up; lengths
are scaled (mocap files are usually in centimetres).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dve.client.errors import ClientError
from dve.sim import quat

_AXES = {"X": np.array([1.0, 0.0, 0.0]), "Y": np.array([0.0, 1.0, 0.0]),
         "Z": np.array([0.0, 0.0, 1.0])}
#: +90° about X: BVH's Y-up frame into dve's Z-up one.
_Y_UP_TO_Z_UP = quat.from_axis_angle(np.array([1.0, 0.0, 0.0]), np.pi / 2)


class BvhError(ClientError):
    """A BVH file that cannot be parsed; the message names the line."""


@dataclass(frozen=True)
class BvhJoint:
    name: str
    parent: int  # -1 for the root
    offset: np.ndarray  # (3,)
    channels: tuple[str, ...]
    first_channel: int


@dataclass(frozen=True)
class BvhMotion:
    """A skeleton's joint names and its per-frame world poses (``(F, J, 3)``, ``(F, J, 4)``).

    Any clip that forward kinematics turned into world poses (BVH, DeepMimic) is one.
    """

    joints: tuple[str, ...]
    frame_time: float
    positions: np.ndarray
    orientations: np.ndarray
    #: How far a walking clip's root moves per loop: each replay starts where the last ended.
    cycle_shift: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def frames(self) -> int:
        return len(self.positions)

    @property
    def duration(self) -> float:
        return self.frames * self.frame_time

    def index(self, name: str) -> int:
        if name not in self.joints:
            raise BvhError(f"no joint {name!r}; joints are {', '.join(self.joints)}")
        return self.joints.index(name)

    def pose(self, t: float, joints: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """Poses of ``joints`` at time ``t`` (looping), blended between neighbouring frames."""
        cycle, f = divmod(t / self.frame_time, self.frames)
        lo = int(f)
        hi = (lo + 1) % self.frames
        w = f - lo
        after = self.positions[hi, joints] + (self.cycle_shift if hi < lo else 0.0)
        p = (1.0 - w) * self.positions[lo, joints] + w * after + cycle * self.cycle_shift
        a, b = self.orientations[lo, joints], self.orientations[hi, joints]
        b = np.where((np.sum(a * b, axis=1) < 0)[:, None], -b, b)
        return p, quat.normalize((1.0 - w) * a + w * b)


class _Tokens:
    def __init__(self, text: str) -> None:
        self.items = [(n, tok) for n, line in enumerate(text.splitlines(), 1)
                      for tok in line.split()]
        self.at = 0

    def next(self) -> tuple[int, str]:
        if self.at >= len(self.items):
            raise BvhError("file ends early")
        item = self.items[self.at]
        self.at += 1
        return item

    def expect(self, word: str) -> int:
        line, tok = self.next()
        if tok.upper() != word.upper():
            raise BvhError(f"line {line}: expected {word}, found {tok!r}")
        return line

    def number(self) -> float:
        line, tok = self.next()
        try:
            return float(tok)
        except ValueError:
            raise BvhError(f"line {line}: {tok!r} is not a number") from None


def _parse_joint(tokens: _Tokens, name: str, parent: int, joints: list[BvhJoint],
                 channel_count: list[int]) -> None:
    tokens.expect("{")
    tokens.expect("OFFSET")
    offset = np.array([tokens.number() for _ in range(3)])
    line = tokens.expect("CHANNELS")
    n = int(tokens.number())
    channels = tuple(tokens.next()[1] for _ in range(n))
    for channel in channels:
        if channel[:1].upper() not in _AXES or channel[1:].lower() not in ("position", "rotation"):
            raise BvhError(f"line {line}: unknown channel {channel!r}")
    me = len(joints)
    joints.append(BvhJoint(name, parent, offset, channels, channel_count[0]))
    channel_count[0] += n
    while True:
        line, tok = tokens.next()
        key = tok.upper()
        if key == "JOINT":
            _parse_joint(tokens, tokens.next()[1], me, joints, channel_count)
        elif key == "END":
            tokens.expect("Site")
            tokens.expect("{")
            tokens.expect("OFFSET")
            for _ in range(3):
                tokens.number()
            tokens.expect("}")
        elif key == "}":
            return
        else:
            raise BvhError(f"line {line}: unexpected {tok!r} in joint {name}")


def parse_bvh(text: str, scale: float = 1.0, y_up: bool = True) -> BvhMotion:
    """Parse a BVH file's text and compute every frame's joint poses in dve's frame."""
    tokens = _Tokens(text)
    tokens.expect("HIERARCHY")
    tokens.expect("ROOT")
    joints: list[BvhJoint] = []
    count = [0]
    _parse_joint(tokens, tokens.next()[1], -1, joints, count)
    tokens.expect("MOTION")
    tokens.expect("Frames:")
    frames = int(tokens.number())
    tokens.expect("Frame")
    tokens.expect("Time:")
    frame_time = tokens.number()
    if frames < 1 or not frame_time > 0:
        raise BvhError(f"need at least one frame and a positive frame time ({frames}, "
                       f"{frame_time})")
    values = [tokens.number() for _ in range(frames * count[0])]
    if tokens.at != len(tokens.items):
        raise BvhError(f"{len(tokens.items) - tokens.at} values after the last frame")
    data = np.array(values).reshape(frames, count[0])
    local_p, local_q = _local_poses(joints, data, scale)
    positions, orientations = forward_kinematics([j.parent for j in joints], local_p, local_q)
    if y_up:
        positions, orientations = y_up_to_z_up(positions, orientations)
    return BvhMotion(tuple(j.name for j in joints), frame_time, positions, orientations)


def _local_poses(joints: list[BvhJoint], data: np.ndarray, scale: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Each joint's pose in its parent's frame, per frame, from the channel values."""
    frames = len(data)
    local_p = np.tile(np.array([j.offset for j in joints]) * scale, (frames, 1, 1))
    local_q = np.tile(quat.IDENTITY, (frames, len(joints), 1))
    for j, joint in enumerate(joints):  # the skeleton's joints, each vectorized over frames
        for k, channel in enumerate(joint.channels):
            column = data[:, joint.first_channel + k]
            axis = _AXES[channel[0].upper()]
            if channel[1:].lower() == "position":
                local_p[:, j] += np.outer(column * scale, axis)  # offset + channel
            else:
                turn = quat.from_axis_angle(np.tile(axis, (frames, 1)), np.radians(column))
                local_q[:, j] = quat.multiply(local_q[:, j], turn)
    return local_p, local_q


def forward_kinematics(parents: list[int], local_p: np.ndarray, local_q: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """World poses ``(F, J, 3)``/``(F, J, 4)`` from poses in the parents' frames.

    Parents come before their children; the loop is over the skeleton's joints, each step
    vectorized over every frame.
    """
    positions = np.zeros_like(local_p)
    orientations = np.zeros_like(local_q)
    for j, parent in enumerate(parents):
        if parent < 0:
            positions[:, j] = local_p[:, j]
            orientations[:, j] = local_q[:, j]
        else:
            parent_q = orientations[:, parent]
            positions[:, j] = positions[:, parent] + quat.rotate(parent_q, local_p[:, j])
            orientations[:, j] = quat.multiply(parent_q, local_q[:, j])
    return positions, orientations


def y_up_to_z_up(positions: np.ndarray, orientations: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Turn Y-up poses into dve's Z-up frame (a joint at rest stays at rest)."""
    turn = np.broadcast_to(_Y_UP_TO_Z_UP, orientations.shape)
    return (quat.rotate(turn, positions),
            quat.multiply(quat.multiply(turn, orientations), quat.conjugate(turn)))


def load_bvh(path: str | Path, scale: float = 1.0, y_up: bool = True) -> BvhMotion:
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise BvhError(f"cannot read {path}: {exc.strerror}") from exc
    except UnicodeDecodeError as exc:
        raise BvhError(f"{path} is not a text file") from exc
    try:
        return parse_bvh(text, scale, y_up)
    except BvhError as exc:
        raise BvhError(f"{path}: {exc}") from exc
