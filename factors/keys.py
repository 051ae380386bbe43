"""Multi-robot key scheme.

Keyframe poses are ``gtsam.LabeledSymbol('x', label, id)`` and submap anchors
``gtsam.LabeledSymbol('s', label, id)``, where ``label`` is one character per robot. Robots get labels in
the order they first appear (a-z, A-Z, 0-9: 62 robots). The order is part of the journal, so replaying a
session assigns the same labels.
"""

from __future__ import annotations

import string

import gtsam
import numpy as np

POSE_CHR = "x"
SUBMAP_CHR = "s"
ROBOT_LABELS = string.ascii_lowercase + string.ascii_uppercase + string.digits
MAX_INDEX = (1 << 48) - 1


class KeySchemeError(ValueError):
    pass


class KeyScheme:
    """Robot name <-> label character, and keys for poses and submaps."""

    def __init__(self, robots: list[str] | None = None):
        self._label_of: dict[str, str] = {}
        self._robot_of: dict[str, str] = {}
        for r in robots or []:
            self.label(r)

    @property
    def robots(self) -> list[str]:
        return list(self._label_of)

    def label(self, robot: str) -> str:
        label = self._label_of.get(robot)
        if label is None:
            if len(self._label_of) >= len(ROBOT_LABELS):
                raise KeySchemeError(f"more than {len(ROBOT_LABELS)} robots in one graph")
            label = ROBOT_LABELS[len(self._label_of)]
            self._label_of[robot] = label
            self._robot_of[label] = robot
        return label

    def peek_label(self, robot: str) -> str:
        """The label ``robot`` has or would get next, without handing it out (a message may still be refused)."""
        label = self._label_of.get(robot)
        if label is not None:
            return label
        if len(self._label_of) >= len(ROBOT_LABELS):
            raise KeySchemeError(f"more than {len(ROBOT_LABELS)} robots in one graph")
        return ROBOT_LABELS[len(self._label_of)]

    def peek_pose(self, robot: str, kf_id: int) -> int:
        """:meth:`pose` without handing out a label to a new robot."""
        return self._key(POSE_CHR, robot, kf_id, self.peek_label(robot))

    def peek_submap(self, robot: str, submap_id: int) -> int:
        return self._key(SUBMAP_CHR, robot, submap_id, self.peek_label(robot))

    def pose(self, robot: str, kf_id: int) -> int:
        return self._key(POSE_CHR, robot, kf_id)

    def submap(self, robot: str, submap_id: int) -> int:
        return self._key(SUBMAP_CHR, robot, submap_id)

    def _key(self, chr_: str, robot: str, index: int, label: str | None = None) -> int:
        if not 0 <= index <= MAX_INDEX:
            raise KeySchemeError(f"index {index} outside [0, 2^48)")
        return gtsam.LabeledSymbol(ord(chr_), ord(label or self.label(robot)), index).key()

    def decode(self, key: int) -> tuple[str, str, int]:
        """key -> (kind character, robot name, index)."""
        sym = gtsam.LabeledSymbol(key)
        label = chr(sym.label())
        robot = self._robot_of.get(label)
        if robot is None:
            raise KeySchemeError(f"key {key} has unknown robot label {label!r}")
        return chr(sym.chr()), robot, sym.index()

    def split(self, keys) -> tuple[np.ndarray, list[str], np.ndarray]:
        """Vectorized :meth:`decode` of many keys: (kind characters, robot names, indices)."""
        kinds, labels, indices = self.split_codes(keys)
        return kinds, [self._robot_of.get(chr(c), "") for c in labels.tolist()], indices

    def split_codes(self, keys) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(kind characters, robot label characters, indices) as arrays; :meth:`robot_of_code` names a label.

        ``LabeledSymbol`` packs the kind character in the top 8 bits, the robot label in the next 8 and the
        index in the low 48.
        """
        k = np.asarray(keys, dtype=np.uint64)
        kinds = (k >> np.uint64(56)).astype(np.uint8)
        labels = ((k >> np.uint64(48)) & np.uint64(0xFF)).astype(np.uint8)
        return kinds, labels, (k & np.uint64(MAX_INDEX)).astype(np.int64)

    def robot_of_code(self, label: int) -> str:
        return self._robot_of.get(chr(label), "")

    def describe(self, key: int) -> str:
        """Human-readable key, e.g. ``x:robot1:42``."""
        try:
            kind, robot, index = self.decode(key)
        except KeySchemeError:
            return str(key)
        return f"{kind}:{robot}:{index}"
