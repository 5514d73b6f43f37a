"""The devices a configuration names, and a rig of wire-level simulators to stand in for them.

`build_devices` turns the `[arm]`, `[emg]` and `[glove]` tables into drivers: "sim" is the
in-process simulated device, the hardware names are the real drivers. `SimulatedRig` starts
the three wire-level simulators — the Bento Arm's servo bus on a pty, the Trigno SDK server on
loopback, the CyberGlove on a pty — driven by one virtual person from one start time, and
gives the configuration that points the real drivers at them (used by `bento-lfd demo`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

from daemon.config import Config
from daemon.runtime import Devices
from daemon.synthetic import person_for
from drivers.fake import fakes_from_config


class DeviceConfigError(ValueError):
    """A device the configuration names cannot be built (the message names the key)."""


def build_devices(cfg: Config, seed: int = 0) -> Devices:
    """The configured devices; "sim" gives in-process simulated devices."""
    built = {"arm": ("sim", "dynamixel"), "emg": ("sim", "trigno"),
             "glove": ("sim", "cyberglove")}
    chosen = {"arm": cfg.arm.driver, "emg": cfg.emg.driver, "glove": cfg.glove.driver}
    unbuilt = [f"{k}.driver = {v!r}" for k, v in chosen.items() if v not in built[k]]
    if unbuilt:
        raise DeviceConfigError(f"{', '.join(unbuilt)}: that device driver is not built yet "
                                f"in this version of bento-lfd")
    # The simulated person watches the robot's elbow only when the arm is simulated too.
    arm, emg, glove = fakes_from_config(cfg, person_for(cfg, seed),
                                        watch_elbow=cfg.arm.driver == "sim")
    if cfg.arm.driver == "dynamixel":
        arm = bento_arm(cfg)
    if cfg.glove.driver == "cyberglove":
        glove = cyberglove(cfg)
    if cfg.emg.driver == "trigno":
        emg = trigno(cfg)
    return Devices(arm, emg, glove)


def trigno(cfg: Config) -> Any:
    import functools

    from drivers.trigno import TrignoEmg
    from policy.roll import estimator_for

    e = cfg.emg
    roll = functools.partial(estimator_for, axis=tuple(e.forearm_axis),
                             time_constant_s=e.roll_time_constant_s)
    return TrignoEmg(e.host, e.command_port, e.emg_port, e.aux_port, port_set=e.port_set,
                     wrist_imu=e.wrist_imu, roll_factory=roll,
                     stale_timeout_s=e.stale_timeout_s)


def cyberglove(cfg: Config) -> Any:
    from drivers.cyberglove.calibration import CalibrationError
    from drivers.cyberglove.driver import CyberGlove

    g = cfg.glove
    try:
        return CyberGlove(g.port, g.baud, n_sensors=g.sensors, rate_hz=g.rate_hz,
                          calibration=g.calibration)
    except CalibrationError as exc:
        raise DeviceConfigError(f"glove.calibration: {exc}") from None


def bento_arm(cfg: Config) -> Any:
    from drivers.bento import BentoArm

    a = cfg.arm
    return BentoArm.from_config(a, max_velocity=cfg.safety.max_velocity, retries=a.retries,
                                margin_s=a.timeout_margin_s, watchdog_s=a.watchdog_s,
                                temperature_warning_c=a.temperature_warning_c,
                                temperature_error_c=a.temperature_error_c)


class SimulatedRig:
    """The three wire-level simulators, one virtual person, one start time.

    ``async with SimulatedRig(cfg, seed) as (cfg_real, devices):`` starts the servo bus (pty),
    the Trigno server (loopback, ephemeral ports) and the glove (pty), and yields the
    configuration with `driver = "dynamixel" | "trigno" | "cyberglove"` pointed at them and
    the real drivers built from it. The person watches the simulated arm's elbow, as a
    person watches their prosthesis, so their EMG tracks the curl they intend.
    """

    def __init__(self, cfg: Config, seed: int = 0) -> None:
        self.cfg = cfg
        self.seed = seed
        self.person = person_for(cfg, seed)
        self._servo: Any = None
        self._glove: Any = None
        self._trigno: Any = None

    def _elbow_error(self, person_t: float) -> float | None:
        j = self.cfg.arm.joints.elbow
        ticks = self._servo.position(j.id)
        angle = ticks * 2.0 * math.pi / 4096.0
        if j.direction < 0:
            angle = 2.0 * math.pi - angle
        return float(self.person.intended_elbow(person_t)) - angle

    async def __aenter__(self) -> tuple[Config, Devices]:
        from drivers.sim.glove_sim import GloveSimulator
        from drivers.sim.servo_bus import ServoBusSimulator
        from drivers.sim.trigno_server import TrignoSimulator

        c = self.cfg
        self._servo = ServoBusSimulator(c.arm.protocol, baud=c.arm.baud, return_delay_us=0)
        arm_port = self._servo.start()
        t0 = time.monotonic()
        self._glove = GloveSimulator(self.person, n_sensors=c.glove.sensors, start_t=t0)
        glove_port = self._glove.start()
        self._trigno = TrignoSimulator(self.person, biceps=tuple(c.emg.biceps),
                                       triceps=tuple(c.emg.triceps), wrist_imu=c.emg.wrist_imu,
                                       port_set=c.emg.port_set, start_t=t0,
                                       elbow_error=self._elbow_error)
        ports = await self._trigno.start()
        real = dataclasses.replace(
            c,
            arm=dataclasses.replace(c.arm, driver="dynamixel", port=arm_port,
                                    # the simulators share this process's GIL
                                    timeout_margin_s=max(c.arm.timeout_margin_s, 0.012)),
            emg=dataclasses.replace(c.emg, driver="trigno", host="127.0.0.1",
                                    command_port=ports["command"], emg_port=ports["emg"],
                                    aux_port=ports["aux"]),
            glove=dataclasses.replace(c.glove, driver="cyberglove", port=glove_port))
        return real, build_devices(real, self.seed)

    async def __aexit__(self, *exc: object) -> None:
        if self._trigno is not None:
            await self._trigno.stop()
        if self._glove is not None:
            self._glove.stop()
        if self._servo is not None:
            self._servo.stop()
