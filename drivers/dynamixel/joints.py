"""The Bento Arm's joints: servo id, limits, velocity limit and mounting direction.

A joint's angle is its servo's position through `units.ticks_to_rad`; the limits the
driver enforces are these intersected with the servo's own, read at connect.
"""

from __future__ import annotations

from dataclasses import dataclass

from .units import RAD_PER_TICK

__all__ = ["BENTO_JOINTS", "JOINT_NAMES", "Joint"]

JOINT_NAMES = ("shoulder", "elbow", "wrist_rot", "wrist_flex", "hand")


@dataclass(frozen=True)
class Joint:
    """One joint: servo id, limits [rad], velocity limit [rad/s], mounting direction."""

    name: str
    id: int
    min_rad: float
    max_rad: float
    max_velocity: float = 2.0
    direction: int = 1

    def __post_init__(self) -> None:
        if self.direction not in (1, -1):
            raise ValueError(f"{self.name}: direction must be +1 or -1")
        if not self.min_rad < self.max_rad:
            raise ValueError(f"{self.name}: min_rad must be below max_rad")
        if not self.max_velocity > 0:
            raise ValueError(f"{self.name}: max_velocity must be > 0")


def _bento_joint(name: str, servo_id: int, lo: int, hi: int) -> Joint:
    return Joint(name, servo_id, lo * RAD_PER_TICK, hi * RAD_PER_TICK)


#: The Bento Arm as brachIOplexus configures it (position limits in ticks x 2*pi/4096).
BENTO_JOINTS = (_bento_joint("shoulder", 1, 1028, 3073), _bento_joint("elbow", 2, 1784, 2570),
                _bento_joint("wrist_rot", 3, 1028, 3073),
                _bento_joint("wrist_flex", 4, 790, 3328), _bento_joint("hand", 5, 1928, 2800))
