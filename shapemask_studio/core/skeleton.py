"""The skeleton: ~20 main joints regressed from the body's coefficients (paper: "Skeleton estimation")."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Joint:
    name: str
    parent: str | None
    anny_bone: str  # the anny rig bone whose head is this joint (training ground truth)


JOINTS: tuple[Joint, ...] = (
    Joint("pelvis", None, "root"),
    Joint("spine", "pelvis", "spine03"),
    Joint("chest", "spine", "spine01"),
    Joint("neck", "chest", "neck01"),
    Joint("head", "neck", "head"),
    Joint("clavicle_l", "chest", "clavicle.L"),
    Joint("shoulder_l", "clavicle_l", "upperarm01.L"),
    Joint("elbow_l", "shoulder_l", "lowerarm01.L"),
    Joint("wrist_l", "elbow_l", "wrist.L"),
    Joint("clavicle_r", "chest", "clavicle.R"),
    Joint("shoulder_r", "clavicle_r", "upperarm01.R"),
    Joint("elbow_r", "shoulder_r", "lowerarm01.R"),
    Joint("wrist_r", "elbow_r", "wrist.R"),
    Joint("hip_l", "pelvis", "upperleg01.L"),
    Joint("knee_l", "hip_l", "lowerleg01.L"),
    Joint("ankle_l", "knee_l", "foot.L"),
    Joint("toe_l", "ankle_l", "toe3-1.L"),
    Joint("hip_r", "pelvis", "upperleg01.R"),
    Joint("knee_r", "hip_r", "lowerleg01.R"),
    Joint("ankle_r", "knee_r", "foot.R"),
    Joint("toe_r", "ankle_r", "toe3-1.R"),
)
JOINT_NAMES = tuple(j.name for j in JOINTS)


def parent_index(joint: Joint) -> int:
    """Index of a joint's parent in :data:`JOINTS`, -1 for the root."""
    return -1 if joint.parent is None else JOINT_NAMES.index(joint.parent)


def bones(parents: np.ndarray) -> np.ndarray:
    """(J-1, 2) int pairs (parent, child) for drawing, from a (J,) parent array."""
    return np.array([(int(p), i) for i, p in enumerate(parents) if p >= 0], dtype=np.int32).reshape(-1, 2)


def skeleton_dict(names, parents, positions_m: np.ndarray) -> dict:
    """JSON-ready skeleton: names, parents and positions in metres."""
    return {
        "units": "m",
        "frame": "canonical (Z up, facing -Y, +X the body's left)",
        "joints": [
            {"name": str(n), "parent": (str(names[p]) if p >= 0 else None), "position": [round(float(x), 5) for x in pos]}
            for n, p, pos in zip(names, parents, positions_m)
        ],
    }
