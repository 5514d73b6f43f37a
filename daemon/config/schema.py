"""The one configuration file, parsed once into frozen dataclasses.

The dataclass defaults below *are* the embedded default configuration (simulated devices);
`config.toml` at the repository root spells the same values out and a test keeps the two equal.
A user's file is laid over the defaults table by table: a key it leaves out keeps its default.
Every unknown key, wrong type or impossible value is a `ConfigError` naming the key.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_args, get_origin, get_type_hints

TAU_TWO_PI_TICKS = 2.0 * math.pi / 4096.0  # Dynamixel MX: 4096 ticks per revolution

# Bounds on values that the schema accepts, each from what the hardware or the process allows
# (a value outside them would turn a safety function off or break the daemon later).
#: The fastest Bento servo's no-load speed: MX-64 at 12 V, 63 rpm (ROBOTIS e-manual, Bento BOM).
MAX_JOINT_VELOCITY = round(63 * 2 * math.pi / 60, 2)
#: The MX servos' Temperature Limit (control table, default 80 degC): above it they shut down.
MAX_TEMPERATURE_C = 80.0
#: The shortest tick: one Bento bus transaction pair takes 1.4-4.5 ms (README, "Hardware").
MIN_TICK_S = 0.010
#: Hashed weights: 6 vectors per learner of this many float64 (2**20: 48 MiB per learner).
MAX_MEMORY = 1 << 20
#: Baud rates the MX servos can be set to (control table Baud Rate: 1.0 address 4, 2.0 address 8).
DYNAMIXEL_BAUDS = {1: (9600, 19200, 57600, 115200, 200000, 250000, 400000, 500000, 1000000,
                       2250000, 2500000, 3000000),
                   2: (9600, 57600, 115200, 1000000, 2000000, 3000000, 4000000, 4500000)}
#: CiA 301 / CiA 102 bit rates.
CAN_BITRATES = (10000, 20000, 50000, 125000, 250000, 500000, 800000, 1000000)
#: The CyberGlove's serial rates (115200 as shipped; 9600-57600 on older units).
GLOVE_BAUDS = (9600, 19200, 38400, 57600, 115200)
#: A configuration file is a few kB.
MAX_FILE_BYTES = 1 << 20


class ConfigError(ValueError):
    """A configuration problem; the message names the file and the key."""


Check = Callable[[Any], str | None]


def _positive(v: Any) -> str | None:
    return None if v > 0 else "must be > 0"


def _non_negative(v: Any) -> str | None:
    return None if v >= 0 else "must be >= 0"


def _unit_interval(v: Any) -> str | None:
    return None if 0.0 <= v <= 1.0 else "must be within [0, 1]"


def _open_unit(v: Any) -> str | None:
    return None if 0.0 < v < 1.0 else "must be within (0, 1)"


def _within(lo: float, hi: float, why: str = "") -> Check:
    """A bound the hardware or the process imposes; `why` says where it comes from."""

    def check(v: Any) -> str | None:
        if lo <= v <= hi:
            return None
        return f"must be within [{lo:g}, {hi:g}]" + (f" ({why})" if why else "")

    return check


def _port(v: Any) -> str | None:
    return None if 0 <= v <= 65535 else "must be a TCP port number (0-65535)"


def _one_of(*choices: Any) -> Check:
    def check(v: Any) -> str | None:
        return None if v in choices else "must be one of " + ", ".join(repr(c) for c in choices)

    return check


def _each(check: Check) -> Check:
    def each(values: Any) -> str | None:
        for v in values:
            problem = check(v)
            if problem:
                return f"every element {problem} (got {v!r})"
        return None

    return each


def _non_empty(v: Any) -> str | None:
    return None if len(v) > 0 else "must not be empty"


def opt(default: Any, doc: str, unit: str = "", check: Check | None = None) -> Any:
    """A documented configuration key (the README table is generated from these)."""
    meta = {"doc": doc, "unit": unit, "check": check}
    if isinstance(default, list | dict):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class DaemonConfig:
    tick_s: float = opt(0.040, "learning tick: arm read, learner update, elbow command", "s",
                        _within(MIN_TICK_S, 0.5, "the arm's bus needs up to ~5 ms a tick"))
    action_hold_s: float = opt(0.075, "how long a sampled learner action persists (at least "
                               "one tick)", "s", _within(MIN_TICK_S, 2.0))
    event_loop: str = opt("uvloop", "asyncio event loop; falls back to the standard loop "
                          "when uvloop is missing", "", _one_of("uvloop", "asyncio"))
    realtime_priority: int = opt(0, "SCHED_FIFO priority for the daemon (1-99); 0 leaves the "
                                 "normal scheduler", "", lambda v: None if 0 <= v <= 99
                                 else "must be within 0..99")
    lock_memory: bool = opt(False, "mlockall() the process so it never pages during control")
    state_dir: str = opt("", "directory for recordings, weights and the status socket; "
                         "empty: $STATE_DIRECTORY, else ./bento-lfd-state")
    status_socket: str = opt("status.sock", "status socket; a relative name lives in "
                             "$RUNTIME_DIRECTORY, else /run/bento-lfd if it exists, else "
                             "state_dir")
    log_level: str = opt("info", "logging threshold", "",
                         _one_of("debug", "info", "warning", "error"))


@dataclass(frozen=True)
class SafetyConfig:
    max_velocity: float = opt(2.0, "bound on every joint velocity command", "rad/s",
                              _within(0.01, MAX_JOINT_VELOCITY, "the MX-64's no-load speed"))
    emg_stale_s: float = opt(0.100, "EMG older than this stops the elbow", "s",
                             _within(0.02, 0.5, "longer would leave the elbow unwatched"))
    arm_stale_s: float = opt(0.100, "arm feedback older than this stops every joint", "s",
                             _within(0.01, 0.5, "longer would leave the arm unwatched"))
    target_stale_s: float = opt(0.250, "glove/IMU targets older than this count as unknown "
                                "(no teleoperation toward them, no learning from them)", "s",
                                _within(0.02, 2.0))
    on_stop: str = opt("hold", "after a stop at shutdown: hold position with torque or "
                       "switch torque off", "", _one_of("hold", "torque_off"))


@dataclass(frozen=True)
class JointConfig:
    id: int = opt(1, "servo ID on the bus (or CANopen node id)", "",
                  _within(1, 252, "Dynamixel ids; 253-254 are reserved and broadcast"))
    min_rad: float = opt(0.0, "lower position limit", "rad")
    max_rad: float = opt(2.0 * math.pi, "upper position limit", "rad")
    max_velocity: float = opt(2.0, "this joint's velocity limit (the gate uses the smaller "
                              "of this and [safety] max_velocity)", "rad/s",
                              _within(0.01, MAX_JOINT_VELOCITY, "the MX-64's no-load speed"))
    direction: int = opt(1, "+1, or -1 for a servo mounted reversed", "", _one_of(1, -1))
    counts_per_rad: float = opt(4096.0 / (2.0 * math.pi), "CANopen drives: position counts "
                                "per joint radian (encoder counts x gear ratio / 2 pi); the "
                                "drive's velocity unit must be counts/s", "1/rad", _positive)
    zero_rad: float = opt(0.0, "CANopen drives: the joint angle at position count 0", "rad")


def _joint(servo_id: int, lo_ticks: int, hi_ticks: int, direction: int = 1) -> Any:
    # Bento Arm defaults from brachIOplexus, position ticks x 2*pi/4096, rounded to 1 mrad.
    return field(default_factory=lambda: JointConfig(
        id=servo_id,
        min_rad=round(lo_ticks * TAU_TWO_PI_TICKS, 3),
        max_rad=round(hi_ticks * TAU_TWO_PI_TICKS, 3),
        direction=direction,
    ))


@dataclass(frozen=True)
class JointsConfig:
    shoulder: JointConfig = _joint(1, 1028, 3073)
    elbow: JointConfig = _joint(2, 1784, 2570)
    wrist_rot: JointConfig = _joint(3, 1028, 3073)
    wrist_flex: JointConfig = _joint(4, 790, 3328)
    hand: JointConfig = _joint(5, 1928, 2800)

    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(self))

    def get(self, name: str) -> JointConfig:
        return getattr(self, name)


@dataclass(frozen=True)
class ArmConfig:
    driver: str = opt("sim", "arm driver", "", _one_of("sim", "dynamixel", "canopen"))
    port: str = opt("/dev/ttyUSB0", "serial port of the USB2Dynamixel/U2D2")
    baud: int = opt(1_000_000, "bus baud rate", "bit/s", _positive)
    protocol: int = opt(1, "Dynamixel protocol version", "", _one_of(1, 2))
    retries: int = opt(1, "retries of a bus transaction that got no (valid) reply", "",
                       _within(0, 3))
    timeout_margin_s: float = opt(0.002, "added to each reply timeout computed from the baud "
                                  "rate, reply length and return delay", "s",
                                  _within(0.0, 0.02))
    watchdog_s: float = opt(0.1, "Protocol 2.0 Bus Watchdog: servos stop by themselves when "
                            "commands stop arriving for this long (20 ms units, 1-127)", "s",
                            _positive)
    lookahead_s: float = opt(0.12, "Dynamixel: a velocity command's goal lies this far ahead "
                             "(present position + v x lookahead_s), so a joint stops by itself "
                             "within it when commands stop arriving", "s", _positive)
    temperature_warning_c: float = opt(65.0, "servo temperature shown as a warning", "degC",
                                       _within(20.0, MAX_TEMPERATURE_C))
    temperature_error_c: float = opt(80.0, "servo temperature that latches a fault and stops "
                                     "motion", "degC", _within(
                                         20.0, MAX_TEMPERATURE_C,
                                         "the MX servos' Temperature Limit"))
    can_interface: str = opt("socketcan", "CANopen: python-can interface: socketcan (a "
                             "CAN adapter, or a vcan for simulated drives) or virtual (drives "
                             "simulated in the same process)", "",
                             _one_of("socketcan", "virtual"))
    can_channel: str = opt("can0", "CANopen: bus channel (network interface, or the "
                           "simulator's channel name)", "", _non_empty)
    can_bitrate: int = opt(1_000_000, "CANopen: bit rate, for interfaces that set it (a "
                           "socketcan link's rate is set with `ip link`)", "bit/s",
                           _one_of(*CAN_BITRATES))
    controller_node_id: int = opt(127, "CANopen: the node id of this controller's own "
                                  "heartbeat, which the drives watch", "", _positive)
    heartbeat_period_s: float = opt(0.02, "CANopen: each drive's heartbeat period (written "
                                    "to its object 0x1017)", "s", _positive)
    heartbeat_timeout_s: float = opt(0.1, "CANopen: a drive silent for this long is a fault "
                                     "that stops motion", "s", _positive)
    drive_watchdog_s: float = opt(0.2, "CANopen: drives stop by themselves (arm.loss_reaction) "
                                  "when the controller's heartbeat (sent every tick) is "
                                  "missing this long (object 0x1016)", "s", _positive)
    pdo_timeout_s: float = opt(0.01, "CANopen: wait for each tick's position/velocity PDOs "
                               "after the SYNC", "s", _positive)
    sdo_timeout_s: float = opt(0.1, "CANopen: wait for each configuration (SDO) reply", "s",
                               _positive)
    acceleration: float = opt(20.0, "CANopen: profile acceleration and deceleration of "
                              "every joint", "rad/s^2", _positive)
    quick_stop_deceleration: float = opt(40.0, "CANopen: deceleration of a quick stop",
                                         "rad/s^2", _positive)
    loss_reaction: str = opt("quick_stop", "CANopen: what each drive does when it stops "
                             "hearing this controller (0x6007 abort connection option code), "
                             "written and read back at connect", "",
                             _one_of("quick_stop", "disable_voltage"))
    accept_no_loss_reaction: bool = opt(False, "CANopen: connect to a drive that refuses the "
                                        "loss-of-controller reaction (0x1029/0x6007) anyway; "
                                        "such a drive may keep moving when this process "
                                        "dies: for a bench only")
    joints: JointsConfig = field(default_factory=JointsConfig,
                                 metadata={"doc": "per-joint tables", "unit": "", "check": None})


@dataclass(frozen=True)
class EmgConfig:
    driver: str = opt("sim", "EMG source", "", _one_of("sim", "trigno"))
    host: str = opt("127.0.0.1", "Trigno Control Utility host")
    command_port: int = opt(50040, "SDK command port", "", _port)
    emg_port: int = opt(50043, "EMG data port (50041 on legacy base stations)", "", _port)
    aux_port: int = opt(50044, "AUX/IMU data port (50042 on legacy base stations)", "", _port)
    biceps: list[int] = opt([1, 2], "sensor slots (1-16) on the control arm's biceps, "
                            "averaged", "", _each(lambda v: None if 1 <= v <= 16
                                                  else "must be a slot 1..16"))
    triceps: list[int] = opt([3, 4], "sensor slots (1-16) on the control arm's triceps, "
                             "averaged", "", _each(lambda v: None if 1 <= v <= 16
                                                   else "must be a slot 1..16"))
    wrist_imu: int = opt(5, "sensor slot of the training-wrist IMU", "",
                         lambda v: None if 1 <= v <= 16 else "must be a slot 1..16")
    tau: float = opt(0.037, "per-sample smoothing factor of the rectified EMG", "",
                     _open_unit)
    # Surface EMG at the skin, in volts as the Trigno sends it (drivers/sim/person.py cites
    # the levels); the sensors' input range is +-11 mV at most, so larger levels are a mistake
    # (a 1 V MVC leaves a real signal at ~1e-4 of it, under the deadband).
    rest: float = opt(0.0, "rest level of smoothed |EMG| used when there is no calibration "
                      "file (driver = \"sim\", or emg.uncalibrated)", "V",
                      _within(0.0, 0.011, "the Trigno's EMG input range is +-11 mV at most"))
    mvc: float = opt(3.0e-4, "maximum-contraction level of smoothed |EMG| used when there is "
                     "no calibration file: a few tenths of a mV (the simulated person's)", "V",
                     _within(1e-6, 0.011, "surface EMG; the Trigno's input range is +-11 mV "
                             "at most"))
    uncalibrated: bool = opt(False, "with driver = \"trigno\" and no calibration file, use "
                             "rest/mvc as given instead of refusing to start (surface EMG is "
                             "~10 uV at rest, ~0.05-1 mV at full effort)")
    calibration: str = opt("", "per-channel normalisation file from `bento-lfd calibrate "
                           "emg`; empty: use rest/mvc")
    port_set: str = opt("im", "data ports of the base station: \"im\" (Trigno IM/Avanti, "
                        "50043/50044) or \"legacy\" (50041/50042); emg_port/aux_port override",
                        "", _one_of("im", "legacy"))
    forearm_axis: list[float] = opt([1.0, 0.0, 0.0], "the training forearm's long axis in the "
                                    "wrist IMU's frame (roll is the twist about it)")
    roll_time_constant_s: float = opt(0.5, "complementary filter of the wrist roll (gyroscope "
                                      "vs gravity), when the sensor streams no orientation",
                                      "s", _positive)
    stale_timeout_s: float = opt(0.5, "a data port silent this long while started is a lost "
                                 "link (reconnect); the safety layer's emg_stale_s acts first",
                                 "s", _within(0.05, 10.0))


@dataclass(frozen=True)
class ElbowConfig:
    gain: float = opt(2.0, "elbow velocity per unit of normalised biceps-minus-triceps EMG",
                      "rad/s", _within(0.01, 20.0))
    deadband: float = opt(0.05, "|EMG difference| below this gives no elbow motion", "",
                          _within(0.0, 0.9, "at 1 no effort could move the elbow"))


@dataclass(frozen=True)
class GloveConfig:
    driver: str = opt("sim", "glove source", "", _one_of("sim", "cyberglove"))
    port: str = opt("/dev/ttyUSB1", "glove serial port")
    baud: int = opt(115200, "glove baud rate", "bit/s", _one_of(*GLOVE_BAUDS))
    sensors: int = opt(18, "sensors per record", "", _one_of(18, 22))
    rate_hz: float = opt(100.0, "streaming rate", "Hz", _within(1.0, 150.0))
    calibration: str = opt("", "glove calibration JSON; empty: the shipped default")


@dataclass(frozen=True)
class TargetsConfig:
    wrist_flex_offset: float = opt(math.pi, "wrist_flex target when the training wrist's "
                                   "pitch is 0", "rad")
    wrist_flex_gain: float = opt(1.0, "wrist_flex target per radian of training-wrist pitch",
                                 "")
    roll_offset: float = opt(math.pi, "added to the training-wrist roll (zero at the neutral "
                             "pose) before the mirror: wrist_rot target = 2*pi - "
                             "(roll_offset + roll)", "rad")
    finger_sensors: list[int] = opt([4, 5, 6, 7], "glove sensors (0-based) averaged into "
                                    "finger flexion; default index and middle MCP/PIP of an "
                                    "18-sensor glove (22 sensors: [4, 5, 7, 8])", "",
                                    _each(_non_negative))
    finger_closed_rad: float = opt(1.4, "mean finger flexion of a closed fist", "rad",
                                   _positive)
    hand_open_rad: float = opt(3.0, "hand joint angle for an open hand", "rad")
    hand_closed_rad: float = opt(4.2, "hand joint angle for a closed hand", "rad")


@dataclass(frozen=True)
class PolicyConfig:
    joints: list[str] = opt(["wrist_flex", "wrist_rot", "hand"], "joints with an ACRL "
                            "learner each", "", _non_empty)
    tilings: int = opt(25, "offset tilings per resolution", "", _within(1, 128))
    resolutions: list[int] = opt([4, 8], "tiles per input dimension, one tiling set each",
                                 "", _each(_within(1, 64)))
    memory: int = opt(2048, "hashed weight-vector length", "",
                      _within(1, MAX_MEMORY, "6 float64 vectors per learner"))
    hash_seed: int = opt(20170717, "seed of the deterministic tile hash", "",
                         _non_negative)
    gamma: float = opt(0.96, "discount", "", _unit_interval)
    lambda_: float = opt(0.7, "trace decay (TOML key `lambda`)", "", _unit_interval)
    alpha_v: float = opt(0.1, "critic step size, divided by the active feature count m",
                         "", _within(1e-9, 1.0))
    alpha_mu: float = opt(0.02, "actor mean step size, divided by m", "", _within(1e-9, 1.0))
    alpha_sigma_ratio: float = opt(0.25, "alpha_sigma = this x alpha_mu", "",
                                   _within(1e-9, 10.0))
    sigma_c: float = opt(1.0, "sigma scale: sigma = exp(w_sigma.x + log sigma_c)", "rad/s",
                         _within(1e-3, MAX_JOINT_VELOCITY))
    sigma_min: float = opt(0.01, "floor on sigma", "rad/s", _within(1e-6, 1.0))
    trace_cutoff: float = opt(1e-8, "traces below this become exactly zero (no subnormals)",
                              "", _non_negative)
    weights: str = opt("", "learned weights for deploy; empty: <state_dir>/weights.npz")
    deploy_learning: bool = opt(False, "in deploy, sample actions and keep learning wherever "
                                "glove/IMU targets arrive; off: the policies' mean actions")
    checkpoint_s: float = opt(30.0, "while learning online, write the weights atomically this "
                              "often (what a crash or SIGKILL can lose); 0: only at shutdown",
                              "s", _within(0.0, 3600.0))


@dataclass(frozen=True)
class TrainingConfig:
    minutes: float = opt(45.0, "experience per training run", "min", _positive)
    window_s: float = opt(120.0, "learning-curve window", "s", _positive)
    seed: int = opt(0, "random seed of a training run", "", _non_negative)


@dataclass(frozen=True)
class Config:
    daemon: DaemonConfig = field(default_factory=DaemonConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    arm: ArmConfig = field(default_factory=ArmConfig)
    emg: EmgConfig = field(default_factory=EmgConfig)
    elbow: ElbowConfig = field(default_factory=ElbowConfig)
    glove: GloveConfig = field(default_factory=GloveConfig)
    targets: TargetsConfig = field(default_factory=TargetsConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    training: TrainingConfig = field(default_factory=TrainingConfig)
    source: str = field(default="<defaults>", compare=False, metadata={"internal": True})

    def joint_limits(self, name: str) -> tuple[float, float]:
        j = self.arm.joints.get(name)
        return j.min_rad, j.max_rad

    def velocity_bound(self, name: str) -> float:
        return min(self.safety.max_velocity, self.arm.joints.get(name).max_velocity)


# TOML names that are Python keywords.
_TOML_NAME = {"lambda_": "lambda"}


def toml_name(attr: str) -> str:
    return _TOML_NAME.get(attr, attr)


def _type_name(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is list:
        return f"a list of {_type_name(get_args(tp)[0]).split(' ', 1)[1]}s"
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string"}.get(
        tp, getattr(tp, "__name__", str(tp)))


def _coerce(value: Any, tp: Any, key: str) -> Any:
    origin = get_origin(tp)
    if origin is list:
        if not isinstance(value, list):
            raise ConfigError(f"{key}: must be {_type_name(tp)}, got {value!r}")
        inner = get_args(tp)[0]
        return [_coerce(v, inner, f"{key}[{i}]") for i, v in enumerate(value)]
    if tp is bool:
        if isinstance(value, bool):
            return value
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif tp is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            f = float(value)
            if not math.isfinite(f):
                raise ConfigError(f"{key}: must be a finite number, got {value!r}")
            return f
    elif tp is str and isinstance(value, str):
        return value
    raise ConfigError(f"{key}: must be {_type_name(tp)}, got {value!r}")


def _build(cls: type, table: Mapping[str, Any], base: Any, prefix: str) -> Any:
    if not isinstance(table, Mapping):
        raise ConfigError(f"{prefix}: must be a table")
    hints = get_type_hints(cls)
    fields = {toml_name(f.name): f for f in dataclasses.fields(cls)
              if not f.metadata.get("internal")}
    for k in table:
        if k not in fields:
            where = f"{prefix}.{k}" if prefix else k
            known = ", ".join(sorted(fields))
            raise ConfigError(f"{where}: unknown key (known here: {known})")
    values: dict[str, Any] = {}
    for tname, f in fields.items():
        key = f"{prefix}.{tname}" if prefix else tname
        current = getattr(base, f.name)
        tp = hints[f.name]
        if tname not in table:
            values[f.name] = current
            continue
        raw = table[tname]
        if dataclasses.is_dataclass(tp):
            values[f.name] = _build(tp, raw, current, key)
            continue
        v = _coerce(raw, tp, key)
        check = f.metadata.get("check")
        if check is not None:
            problem = check(v)
            if problem:
                raise ConfigError(f"{key}: {problem}, got {raw!r}")
        values[f.name] = v
    return cls(**values)


def _validate(cfg: Config) -> None:
    d = cfg.daemon
    if d.action_hold_s < d.tick_s:
        raise ConfigError(f"daemon.action_hold_s: must be >= daemon.tick_s ({d.tick_s}), "
                          f"got {d.action_hold_s}")
    for name in cfg.arm.joints.names():
        j = cfg.arm.joints.get(name)
        key = f"arm.joints.{name}"
        for attr in ("min_rad", "max_rad"):
            v = getattr(j, attr)
            if not 0.0 <= v <= 2.0 * math.pi:
                raise ConfigError(f"{key}.{attr}: must be within [0, 2*pi] rad "
                                  f"(one servo revolution), got {v}")
        if j.min_rad >= j.max_rad:
            raise ConfigError(f"{key}.min_rad: must be < max_rad ({j.max_rad}), "
                              f"got {j.min_rad}")
    ids = [cfg.arm.joints.get(n).id for n in cfg.arm.joints.names()]
    for name in cfg.arm.joints.names():
        if ids.count(cfg.arm.joints.get(name).id) > 1:
            raise ConfigError(f"arm.joints.{name}.id: {cfg.arm.joints.get(name).id} is used "
                              f"by more than one joint")
    a = cfg.arm
    s = cfg.safety
    if s.arm_stale_s < d.tick_s:
        raise ConfigError(f"safety.arm_stale_s: must be at least one tick ({d.tick_s} s), "
                          f"got {s.arm_stale_s}")
    if a.driver != "canopen" and a.baud not in DYNAMIXEL_BAUDS[a.protocol]:
        raise ConfigError(f"arm.baud: an MX servo on Protocol {a.protocol} runs at one of "
                          f"{', '.join(map(str, DYNAMIXEL_BAUDS[a.protocol]))} bit/s, "
                          f"got {a.baud}")
    units = round(a.watchdog_s / 0.02)
    if not 1 <= units <= 127:
        # 0 would switch the Bus Watchdog off (e-manual, Bus Watchdog: "0 | Deactivate").
        raise ConfigError(f"arm.watchdog_s: the Bus Watchdog counts 1..127 units of 20 ms "
                          f"(0.02-2.54 s; 0 would switch it off), got {a.watchdog_s}")
    if units * 0.02 < 2 * d.tick_s:
        raise ConfigError(f"arm.watchdog_s: must be at least two ticks ({2 * d.tick_s} s) or "
                          f"the servos stop between commands, got {a.watchdog_s}")
    if not 2 * d.tick_s <= a.lookahead_s <= 0.5:
        raise ConfigError(f"arm.lookahead_s: must be within [two ticks ({2 * d.tick_s} s), "
                          f"0.5 s]: shorter stutters between commands, longer lets a joint "
                          f"run on when they stop; got {a.lookahead_s}")
    if a.timeout_margin_s >= 0.5 * d.tick_s:
        raise ConfigError(f"arm.timeout_margin_s: must be under half a tick "
                          f"({0.5 * d.tick_s} s), got {a.timeout_margin_s}")
    if a.driver == "canopen":
        for name in a.joints.names():
            node = a.joints.get(name).id
            if not 1 <= node <= 127:
                raise ConfigError(f"arm.joints.{name}.id: a CANopen node id is 1..127, "
                                  f"got {node}")
            if node == a.controller_node_id:
                raise ConfigError(f"arm.controller_node_id: {node} is also the node id of "
                                  f"arm.joints.{name}")
        if not 1 <= a.controller_node_id <= 127:
            raise ConfigError(f"arm.controller_node_id: a CANopen node id is 1..127, got "
                              f"{a.controller_node_id}")
        if a.heartbeat_timeout_s <= a.heartbeat_period_s:
            raise ConfigError(f"arm.heartbeat_timeout_s: must be longer than "
                              f"heartbeat_period_s ({a.heartbeat_period_s}), got "
                              f"{a.heartbeat_timeout_s}")
        if a.drive_watchdog_s <= 2 * d.tick_s:
            raise ConfigError(f"arm.drive_watchdog_s: must be longer than two ticks "
                              f"({2 * d.tick_s} s: the controller's heartbeat goes out once "
                              f"a tick), got {a.drive_watchdog_s}")
        if a.pdo_timeout_s >= 0.5 * d.tick_s:
            raise ConfigError(f"arm.pdo_timeout_s: must be under half a tick "
                              f"({0.5 * d.tick_s} s: the tick allows the arm read no more), "
                              f"got {a.pdo_timeout_s}")
        for attr in ("heartbeat_period_s", "drive_watchdog_s"):
            v = getattr(a, attr)
            if v > 65.535:
                raise ConfigError(f"arm.{attr}: at most 65.535 s (a 16-bit ms object), "
                                  f"got {v}")
    p = cfg.policy
    seen: set[str] = set()
    for i, name in enumerate(p.joints):
        if name not in cfg.arm.joints.names():
            raise ConfigError(f"policy.joints[{i}]: {name!r} is not a joint of [arm.joints] "
                              f"({', '.join(cfg.arm.joints.names())})")
        if name == "elbow":
            raise ConfigError("policy.joints: the elbow is under the user's EMG control and "
                              "cannot be learned")
        if name in seen:
            raise ConfigError(f"policy.joints[{i}]: {name!r} is listed twice")
        seen.add(name)
    if not p.resolutions:
        raise ConfigError("policy.resolutions: must not be empty")
    m = p.tilings * len(p.resolutions) + 1
    if m > p.memory:
        raise ConfigError(f"policy.memory: must be at least the active feature count "
                          f"{m}, got {p.memory}")
    if cfg.arm.temperature_warning_c >= cfg.arm.temperature_error_c:
        raise ConfigError(f"arm.temperature_warning_c: must be below temperature_error_c "
                          f"({cfg.arm.temperature_error_c}), got {cfg.arm.temperature_warning_c}")
    e = cfg.emg
    if len(e.forearm_axis) != 3 or not any(abs(v) > 0 for v in e.forearm_axis):
        raise ConfigError(f"emg.forearm_axis: must be a non-zero 3-vector, got {e.forearm_axis}")
    if e.mvc <= e.rest:
        raise ConfigError(f"emg.mvc: must be > emg.rest ({e.rest}), got {e.mvc}")
    overlap = set(e.biceps) & set(e.triceps)
    if overlap:
        raise ConfigError(f"emg.triceps: slot(s) {sorted(overlap)} are also biceps slots")
    if not e.biceps:
        raise ConfigError("emg.biceps: must name at least one sensor slot")
    if not e.triceps:
        raise ConfigError("emg.triceps: must name at least one sensor slot")
    # Targets outside a (possibly narrowed) joint range are clamped to it by the target map.
    t = cfg.targets
    for i, s in enumerate(t.finger_sensors):
        if s >= cfg.glove.sensors:
            raise ConfigError(f"targets.finger_sensors[{i}]: sensor {s} does not exist on a "
                              f"{cfg.glove.sensors}-sensor glove (0..{cfg.glove.sensors - 1})")
    if not t.finger_sensors:
        raise ConfigError("targets.finger_sensors: must name at least one sensor")
    if t.hand_open_rad == t.hand_closed_rad:
        raise ConfigError("targets.hand_closed_rad: must differ from hand_open_rad")
    if cfg.training.window_s < d.tick_s:
        raise ConfigError("training.window_s: must be at least one tick")


def from_mapping(table: Mapping[str, Any], source: str = "<mapping>",
                 base: Config | None = None) -> Config:
    """Lay `table` over `base` (default: the embedded defaults) and validate the result."""
    base = base or Config()
    try:
        cfg = _build(Config, table, base, "")
        cfg = dataclasses.replace(cfg, source=source)
        _validate(cfg)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    return cfg


def load(path: str | Path | None = None) -> Config:
    """The embedded defaults, or a configuration file laid over them."""
    if path is None:
        return Config()
    p = Path(path)
    try:
        with p.open("rb") as f:
            # A configuration is a few kB; reading a huge file is a mistake, not a config.
            data = f.read(MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(f"{p}: configuration file not found") from None
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read the configuration file ({exc})") from None
    if len(data) > MAX_FILE_BYTES:
        raise ConfigError(f"{p}: larger than {MAX_FILE_BYTES // 1024} KiB: not a bento-lfd "
                          "configuration file")
    # Windows editors (Notepad) save UTF-8 with a byte-order mark, which TOML does not allow;
    # it carries no meaning, so it is dropped.
    data = data.removeprefix(b"\xef\xbb\xbf")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not UTF-8 text ({exc})") from None
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML ({exc})") from None
    return from_mapping(table, str(p))


def to_mapping(cfg: Config) -> dict[str, Any]:
    """The configuration as plain TOML-shaped data (for manifests and weights files)."""

    def conv(obj: Any) -> Any:
        if dataclasses.is_dataclass(obj):
            return {toml_name(f.name): conv(getattr(obj, f.name))
                    for f in dataclasses.fields(obj) if not f.metadata.get("internal")}
        if isinstance(obj, list):
            return [conv(v) for v in obj]
        return obj

    return conv(cfg)


def schema_rows(cfg: Config | None = None) -> list[tuple[str, str, str, str, str]]:
    """(key, type, value, unit, doc) for every key, in file order; the value is `cfg`'s
    (default: the embedded default, which feeds the README table), as TOML."""
    rows: list[tuple[str, str, str, str, str]] = []

    def walk(cls: type, obj: Any, prefix: str) -> None:
        hints = get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if f.metadata.get("internal"):
                continue
            key = f"{prefix}.{toml_name(f.name)}" if prefix else toml_name(f.name)
            tp = hints[f.name]
            value = getattr(obj, f.name)
            if dataclasses.is_dataclass(tp):
                walk(tp, value, key)
                continue
            rows.append((key, _type_name(tp).split(" ", 1)[1], _toml_value(value),
                         f.metadata.get("unit", ""), f.metadata.get("doc", "")))

    walk(Config, cfg if cfg is not None else Config(), "")
    return rows


def _toml_string(v: str) -> str:
    # A TOML basic string: backslash, quote and control characters must be escaped.
    out = []
    for ch in v:
        if ch in ('"', "\\"):
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04X}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return _toml_string(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def markdown_table() -> str:
    """The README's configuration reference, generated so that it cannot drift."""
    lines = ["| key | type | default | unit | meaning |", "|---|---|---|---|---|"]
    for key, tp, default, unit, doc in schema_rows():
        doc = doc.replace("|", "\\|")  # a literal |EMG| must not split the table's cells
        lines.append(f"| `{key}` | {tp} | `{default}` | {unit} | {doc} |")
    return "\n".join(lines)


def dump_toml(cfg: Config, header: Sequence[str] = ()) -> str:
    """Every key of `cfg` as a TOML file, each with its meaning and unit as a comment;
    `load()` reads it back to an equal `Config`. `header` lines become leading comments."""
    lines = [f"# {h}" if h else "#" for h in header]
    if lines:
        lines.append("")
    # One block per table, in the order tables first appear: a table whose keys were split
    # around a sub-table would otherwise be declared twice, which TOML forbids.
    tables: dict[str, list[str]] = {}
    for key, _tp, value, unit, doc in schema_rows(cfg):
        table, name = key.rsplit(".", 1)
        tables.setdefault(table, []).append(f"{name} = {value}  # {doc}"
                                            + (f" [{unit}]" if unit else ""))
    for i, (table, entries) in enumerate(tables.items()):
        if i:
            lines.append("")
        lines += [f"[{table}]", *entries]
    return "\n".join(lines) + "\n"


def render_toml() -> str:
    """`config.toml` as shipped: every key at its default, with its meaning and unit."""
    return dump_toml(Config(), [
        "bento-lfd configuration: the embedded default (simulated devices).",
        "Every key with its unit and meaning is listed in README.md (Configuration).",
        "A file passed with --config is laid over these defaults table by table."])


def _write_docs(root: Path) -> None:
    """Regenerate config.toml and the README's configuration table from the schema."""
    (root / "config.toml").write_text(render_toml(), encoding="utf-8")
    readme = root / "README.md"
    text = readme.read_text(encoding="utf-8")
    start, end = "<!-- config-table:start -->", "<!-- config-table:end -->"
    i, j = text.index(start) + len(start), text.index(end)
    readme.write_text(text[:i] + "\n" + markdown_table() + "\n" + text[j:], encoding="utf-8")


def main() -> None:
    """`python -m daemon.config`, from the repository root."""
    _write_docs(Path.cwd())
