"""What a simulated CiA 402 drive is: `DriveSpec` (node id, position, limits, speed) and
`Quirks` (what it does where the documents leave the choice to the manufacturer).

Where the documents are silent, `Quirks` (per drive, `DriveSpec.quirks`) has a value for
each plausible behaviour, and the tests run the driver against every one; its defaults are
the CiA power-on values where there are any, and otherwise the choice that leaves a joint
moving (so a test that forgets to configure the drive fails): 0x6007 = 0 no action; a
running drive that leaves OPERATIONAL keeps its last target velocity (it only stops reading
RPDOs); the heartbeat event itself triggers 0x6007.
"""

from __future__ import annotations

from dataclasses import dataclass

from drivers.canopen import protocol as co

__all__ = ["ABORT_TRIGGERS", "LOSS_OBJECT_ACCESS", "DriveSpec", "Quirks", "default_spec"]


#: How a drive answers SDO access to 0x1029:01 / 0x6007 (`Quirks`): "rw" as CiA defines
#: it; "missing" 0x06020000 object does not exist; "no_subindex" 0x06090011; "read_only"
#: 0x06010002 on a write; "ignores_write" acknowledges a write and keeps its value.
LOSS_OBJECT_ACCESS = ("rw", "missing", "no_subindex", "read_only", "ignores_write")
#: Which events run the 0x6007 reaction (`Quirks.abort_trigger`): "heartbeat" the heartbeat
#: event itself; "heartbeat_and_stopped" that, entering NMT STOPPED and reset communication;
#: "leave_operational" only a change out of NMT OPERATIONAL (by 0x1029 or a command).
ABORT_TRIGGERS = ("heartbeat", "heartbeat_and_stopped", "leave_operational")


@dataclass(frozen=True)
class Quirks:
    """What a drive does where CiA 301 / CiA 402 leave it to the manufacturer or say
    nothing (module docstring). Each field's values are every plausible behaviour."""

    #: 0x1029:01 at power-on and after reset communication (CiA 301: 0, pre-operational).
    error_behaviour_default: int = 0
    #: 0x6007 at power-on (manufacturer-specific: 0 no action here, 1 on a FAULHABER MC5005).
    abort_connection_default: int = 0
    #: SDO access to 0x1029:01 and to 0x6007 (`LOSS_OBJECT_ACCESS`).
    error_behaviour_access: str = "rw"
    abort_connection_access: str = "rw"
    #: The 0x6007 values the drive supports; another write is aborted 0x06090030.
    abort_connection_values: tuple[int, ...] = (0, 1, 2, 3)
    #: What runs the 0x6007 reaction (`ABORT_TRIGGERS`).
    abort_trigger: str = "heartbeat"
    #: 0x6007 = 3 done as "quick_stop" (QUICK STOP ACTIVE, then per quick_stop_option) or
    #: as "fault" (FAULT REACTION ACTIVE ramping at 0x6085, then FAULT).
    abort_quick_stop_as: str = "quick_stop"
    #: 0x605A: 2 ends a quick stop in SWITCH ON DISABLED, 6 stays in QUICK STOP ACTIVE.
    quick_stop_option: int = 2
    #: A running drive that leaves OPERATIONAL with no 0x6007 reaction: "keeps_velocity"
    #: (it only stops reading RPDOs) or "quick_stop".
    leaving_operational: str = "keeps_velocity"
    #: The EMCY code of an error reset (CiA 301: any 00xxh).
    emcy_reset_code: int = 0x0000

    def __post_init__(self) -> None:
        for name in ("error_behaviour_access", "abort_connection_access"):
            if getattr(self, name) not in LOSS_OBJECT_ACCESS:
                raise ValueError(f"{name} must be one of {LOSS_OBJECT_ACCESS}")
        if self.abort_trigger not in ABORT_TRIGGERS:
            raise ValueError(f"abort_trigger must be one of {ABORT_TRIGGERS}")
        if self.abort_quick_stop_as not in ("quick_stop", "fault"):
            raise ValueError("abort_quick_stop_as must be quick_stop or fault")
        if self.quick_stop_option not in (2, 6):
            raise ValueError("quick_stop_option must be 2 or 6")
        if self.leaving_operational not in ("keeps_velocity", "quick_stop"):
            raise ValueError("leaving_operational must be keeps_velocity or quick_stop")
        if not 0 <= self.emcy_reset_code <= 0x00FF:
            raise ValueError("emcy_reset_code must be 0x0000-0x00FF")
        if not 0 <= self.error_behaviour_default <= 0xFF:
            raise ValueError("error_behaviour_default must be a u8")
        if not -0x8000 <= self.abort_connection_default <= 0x7FFF:
            raise ValueError("abort_connection_default must be an i16")


@dataclass
class DriveSpec:
    """One simulated drive. Positions in encoder counts, velocities in counts/s."""

    node: int
    position: int = 0
    min_position: int = -100_000  # software limits, 0x607D sub 1 / sub 2
    max_position: int = 100_000
    max_velocity: int = 50_000  # hard cap; 0x607F may lower it
    acceleration: int = 100_000  # counts/s², boot value of 0x6083 and 0x6084
    quirks: Quirks = Quirks()

    def __post_init__(self) -> None:
        if not 1 <= self.node <= co.MAX_NODE:
            raise ValueError(f"node id {self.node} is outside 1..127")
        if not self.min_position <= self.position <= self.max_position:
            raise ValueError(f"node {self.node}: position {self.position} is outside its "
                             f"limits {self.min_position}..{self.max_position}")
        for name in ("min_position", "max_position", "position"):
            if not -(1 << 31) <= getattr(self, name) < (1 << 31):
                raise ValueError(f"node {self.node}: {name} does not fit an int32")
        if not 0 < self.max_velocity < (1 << 31):
            raise ValueError(f"node {self.node}: max_velocity must be positive")
        if not 0 < self.acceleration < (1 << 32):
            raise ValueError(f"node {self.node}: acceleration must be positive")


def default_spec(node: int) -> DriveSpec:
    """The spec `--nodes` uses: centred at 0, ±100,000 counts, 50,000 counts/s."""
    return DriveSpec(node)
