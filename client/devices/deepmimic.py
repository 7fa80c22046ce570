"""DeepMimic motion clips (the ``pybullet_data/data/motions/humanoid3d_*.txt`` that ship in
the pybullet wheel): real human walk, run, jump and dance loops, as tracked joints.

A clip is JSON: ``{"Loop": ..., "Frames": [[duration, root position (3), root rotation,
chest, neck, right hip, right knee, right ankle, right shoulder, right elbow, left hip,
left knee, left ankle, left shoulder, left elbow], ...]}`` with rotations as quaternions
``(w, x, y, z)`` and knees and elbows as one angle about their joint's z axis, Y-up, metres.
Bone offsets are those of pybullet's ``humanoid/humanoid.urdf`` at the 0.25 scale DeepMimic
loads it with; only the chain to the head and hands is built (the legs are not tracked).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from dve.client.devices.bvh_motion import BvhError, BvhMotion, forward_kinematics, y_up_to_z_up
from dve.sim import quat

_SCALE = 0.25
#: (name, parent, offset in the parent's frame) of the tracked chains.
_JOINTS = (
    ("root", -1, (0.0, 0.0, 0.0)),
    ("chest", 0, (0.0, 0.944604, 0.0)),
    ("neck", 1, (0.0, 0.895576, 0.0)),
    ("head", 2, (0.0, 0.7, 0.0)),  # the head sphere's centre above the neck joint
    ("right_shoulder", 1, (-0.0962, 0.974, 0.73244)),
    ("right_elbow", 4, (0.0, -1.099152, 0.0)),
    ("right_wrist", 5, (0.0, -1.035788, 0.0)),
    ("left_shoulder", 1, (-0.0962, 0.974, -0.73244)),
    ("left_elbow", 7, (0.0, -1.099152, 0.0)),
    ("left_wrist", 8, (0.0, -1.035788, 0.0)),
)
#: Column of each rotation in a frame (after the duration): 4 = quaternion, 1 = z angle.
_COLUMNS = {"root": (4, 4), "chest": (8, 4), "neck": (12, 4), "right_shoulder": (25, 4),
            "right_elbow": (29, 1), "left_shoulder": (39, 4), "left_elbow": (43, 1)}
FRAME_WIDTH = 44
#: The tracked head and hands under the names ``dve tracker`` uses for them.
DEFAULT_JOINTS = ["head", "left_wrist", "right_wrist"]


def clip_path(name: str) -> Path:
    """A clip by name (``walk`` → ``humanoid3d_walk.txt``) or by path."""
    given = Path(name)
    if given.exists():
        return given
    try:
        import pybullet_data
    except ImportError:
        raise BvhError("DeepMimic clips ship with pybullet, which is not installed") from None
    folder = Path(pybullet_data.getDataPath()) / "data" / "motions"
    path = folder / f"humanoid3d_{name}.txt"
    if not path.exists():
        clips = sorted(p.stem.removeprefix("humanoid3d_") for p in folder.glob("humanoid3d_*"))
        raise BvhError(f"no DeepMimic clip {name!r}; there are {', '.join(clips)}")
    return path


def _wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    return quat.normalize(np.concatenate((q[..., 1:], q[..., :1]), axis=-1))


def load_deepmimic(name: str) -> BvhMotion:
    """World poses of the head and hand chains for every frame of a clip."""
    path = clip_path(name)
    try:
        frames = np.array(json.loads(path.read_text())["Frames"], dtype=float)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise BvhError(f"{path}: not a DeepMimic clip ({exc})") from exc
    if frames.ndim != 2 or frames.shape[1] != FRAME_WIDTH or len(frames) < 2:
        raise BvhError(f"{path}: frames of {frames.shape[1:]} values, expected {FRAME_WIDTH}")
    n = len(frames)
    local_p = np.tile(np.array([o for _, _, o in _JOINTS]) * _SCALE, (n, 1, 1))
    local_p[:, 0] = frames[:, 1:4]
    local_q = np.tile(quat.IDENTITY, (n, len(_JOINTS), 1))
    z_axis = np.tile([0.0, 0.0, 1.0], (n, 1))
    for j, (joint, _, _) in enumerate(_JOINTS):
        if joint not in _COLUMNS:
            continue
        start, width = _COLUMNS[joint]
        values = frames[:, start : start + width]
        local_q[:, j] = (_wxyz_to_xyzw(values) if width == 4
                         else quat.from_axis_angle(z_axis, values[:, 0]))
    positions, orientations = forward_kinematics([p for _, p, _ in _JOINTS], local_p, local_q)
    positions, orientations = y_up_to_z_up(positions, orientations)
    frame_time = float(np.median(frames[:, 0]))
    # the last frame equals the first one cycle on: the root's horizontal travel per loop
    shift = positions[-1, 0] - positions[0, 0]
    shift[2] = 0.0
    names = tuple(name for name, _, _ in _JOINTS)
    return BvhMotion(names, frame_time, positions[:-1], orientations[:-1], shift)
