"""A joint on a CiA 402 drive (`CanJoint`, the units model) and what the driver knows of
that drive (`DriveNode`).

Units
-----
Joint angles are radians and velocities rad/s at the interface; `CanJoint` is the one place
that converts: ``angle = zero_rad + direction * counts / counts_per_rad``, and velocities
use the same factor per second (the drive's velocity unit must be position counts per
second: set its factor group so if it is not).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from drivers.canopen import cia402, protocol
from drivers.canopen.cia402 import DriveState
from drivers.canopen.protocol import NmtState

__all__ = ["CanJoint", "DriveNode"]


@dataclass(frozen=True)
class CanJoint:
    """One joint on one drive; every device-unit conversion of this driver."""

    name: str
    node: int
    min_rad: float
    max_rad: float
    max_velocity: float
    direction: int = 1
    counts_per_rad: float = 4096.0 / (2.0 * math.pi)
    zero_rad: float = 0.0

    def __post_init__(self) -> None:
        if not 1 <= self.node <= protocol.MAX_NODE:
            raise ValueError(f"joint {self.name}: node id must be 1..127, got {self.node}")
        if self.direction not in (1, -1):
            raise ValueError(f"joint {self.name}: direction must be +1 or -1")
        if not (math.isfinite(self.counts_per_rad) and self.counts_per_rad > 0):
            raise ValueError(f"joint {self.name}: counts_per_rad must be > 0")
        if not self.min_rad < self.max_rad:
            raise ValueError(f"joint {self.name}: min_rad must be < max_rad")

    def angle(self, counts: int) -> float:
        return self.zero_rad + self.direction * counts / self.counts_per_rad

    def counts(self, angle: float) -> int:
        return round((angle - self.zero_rad) * self.counts_per_rad * self.direction)

    def rad_s(self, counts_s: int) -> float:
        return self.direction * counts_s / self.counts_per_rad

    def counts_s(self, rad_s: float) -> int:
        return round(rad_s * self.counts_per_rad * self.direction)

    def limit_counts(self) -> tuple[int, int]:
        a, b = self.counts(self.min_rad), self.counts(self.max_rad)
        return min(a, b), max(a, b)


@dataclass
class DriveNode:
    """What the driver knows of one drive."""

    joint: CanJoint
    statusword: int | None = None
    position: int | None = None
    velocity: int | None = None
    gen1: int = -1                  # the SYNC generation of the last TPDO1 / TPDO2
    gen2: int = -1
    heartbeat_t: float = -math.inf
    nmt: NmtState | None = None
    booted: bool = False            # boot-up message seen (since the last reset we sent)
    configured: bool = False
    reset_seen: bool = False        # booted while configured: its PDO layout is gone
    emcy: dict[str, str] = field(default_factory=dict)
    reported: dict[str, str] = field(default_factory=dict)
    controlword: int = int(cia402.Command.SHUTDOWN)
    enabled_wanted: bool = False
    angle: float = math.nan         # this tick's angle (NaN when it missed the SYNC)
    loss_reaction: str = ""         # what 0x1029/0x6007 were set to at connect, or why not

    @property
    def label(self) -> str:
        return f"{self.joint.name} (node {self.joint.node})"

    @property
    def source(self) -> str:
        return f"arm.{self.joint.name}"

    def state(self) -> DriveState | None:
        if self.statusword is None:
            return None
        try:
            return cia402.decode_state(self.statusword)
        except protocol.ProtocolError:
            return None
