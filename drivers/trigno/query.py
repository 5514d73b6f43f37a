"""The Trigno driver's connect-time dialogue: who is master, which sensors are there, what
they stream, at which rates (→ :class:`~drivers.trigno.info.TrignoInfo`).

At connect the driver queries rather than assumes. First ``MASTER?``: only the master
connection may START (trignoclient); a connection that is not master (another client, or a
stale connection of ours after a lost link) claims it with ``MASTER`` and checks again, and a
claim that fails is an error (:class:`~drivers.trigno.protocol.NotMaster`). Then every slot's
``PAIRED?`` and, for paired slots, ``ACTIVE?`` (asked before anything else of a sensor: an
inactive one answers later queries with garbage). A slot the daemon uses (``slots``: biceps,
triceps; ``wrist_imu``) that is not paired and active is an error naming the slot and its
role (:class:`~drivers.trigno.protocol.SensorMismatch`, kind ``sensor``). A server that
answers ``MASTER?``, ``ACTIVE?`` or ``PAIRED?`` with ``INVALID COMMAND`` does not offer that
check: one log line, and the driver goes on (without ``PAIRED?``, ``ACTIVE?`` YES marks the
paired slots). Then, for paired active slots, ``TYPE?``, ``MODE?``,
``EMGCHANNELCOUNT?``/``AUXCHANNELCOUNT?``; the wrist IMU's AUX channel ``UNITS?`` (which
tell a quaternion ``Q`` from ``g``, ``°/s`` and ``µT``); ``SENSOR n CHANNEL 1 RATE?``;
``FRAME INTERVAL?``, ``MAX SAMPLES EMG?``/``AUX?``, and the optional ``BACKWARDS
COMPATIBILITY?``, ``UPSAMPLING?``, ``ENDIANNESS?``.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass

from drivers.base import DeviceProtocolError

from .channel import TrignoCommandChannel
from .info import (
    IMU_9DOF,
    ORIENTATION_MODES,
    ImuLayout,
    SensorInfo,
    TrignoInfo,
    imu_layout_from_units,
)
from .protocol import (
    N_SLOTS,
    NotMaster,
    PortSet,
    SensorMismatch,
    is_rejection,
    maybe_yes_no,
    parse_number,
    yes_no,
)

__all__ = ["BaseQuery"]

# The driver's logger, as before the package was split: the log lines stay the same.
log = logging.getLogger("drivers.trigno.driver")


@dataclass(frozen=True)
class BaseQuery:
    """What the driver asks of the base at connect, for its settings: ``roles`` maps every
    slot that must hold a paired, active sensor to its role; ``wrist_imu``, ``port_set``,
    ``imu_layout`` and ``open_aux`` as in :class:`~drivers.trigno.driver.TrignoEmg`."""

    name: str
    roles: Mapping[int, str]
    wrist_imu: int | None
    port_set: PortSet
    imu_layout: str
    open_aux: bool

    async def check_master(self, ch: TrignoCommandChannel) -> bool | None:
        """MASTER? (trignoclient: only the master connection starts and stops the stream);
        claim it with MASTER if another connection holds it. None: not offered."""
        reply = await ch.command("MASTER?", check=False)
        if is_rejection(reply):
            log.info("%s: the server does not offer MASTER? (%r): master check skipped",
                     self.name, reply)
            return None
        master = maybe_yes_no(reply)
        if master is None:
            log.warning("%s: MASTER? replied %r: master check skipped", self.name, reply)
            return None
        if master:
            return True
        # Another client, or our own connection from before a lost link, is the master.
        claim = await ch.command("MASTER", check=False)
        if maybe_yes_no(await ch.command("MASTER?", check=False)):
            log.warning("%s: another connection was the master of the Trigno SDK server; "
                        "this one took over (MASTER: %r)", self.name, claim)
            return True
        raise NotMaster(self.name, f"this connection is not the master of the Trigno SDK "
                          f"server (MASTER? NO) and MASTER did not make it one ({claim!r}); "
                          f"only the master can START: close the other client of the "
                          f"Trigno Control Utility")

    async def pairing(self, ch: TrignoCommandChannel
                      ) -> tuple[list[int], dict[int, bool | None]]:
        """The paired slots, and ACTIVE? of each where the server offers it (None: an
        answer that is neither YES nor NO)."""
        paired = await self._paired(ch)
        if paired is None:  # every slot's ACTIVE?: only YES shows a paired sensor
            return await self._active_marks_paired(ch)
        active: dict[int, bool | None] = {}
        offered = True
        for slot in paired:  # asked before anything else of a sensor (trignoclient)
            reply = await ch.command(f"SENSOR {slot} ACTIVE?", check=False)
            if is_rejection(reply):
                log.info("%s: the server does not offer ACTIVE? (%r): active check skipped",
                         self.name, reply)
                offered, active = False, {}
                break
            active[slot] = yes = maybe_yes_no(reply)
            if yes is None:
                log.warning("%s: SENSOR %d ACTIVE? replied %r (taken as not active)",
                            self.name, slot, reply)
        self.check_roles(paired, active if offered else None, "PAIRED? NO")
        return paired, active

    async def _paired(self, ch: TrignoCommandChannel) -> list[int] | None:
        """Every slot's PAIRED?: the paired slots, or None if the server does not offer it."""
        paired: list[int] = []
        for slot in range(1, N_SLOTS + 1):
            reply = await ch.command(f"SENSOR {slot} PAIRED?", check=False)
            if slot == 1 and is_rejection(reply):
                log.info("%s: the server does not offer PAIRED? (%r): ACTIVE? YES marks the "
                         "paired slots", self.name, reply)
                return None
            yes = maybe_yes_no(reply)
            if yes is None:
                raise DeviceProtocolError(self.name, f"SENSOR {slot} PAIRED? replied {reply!r}")
            if yes:
                paired.append(slot)
        return paired

    async def _active_marks_paired(self, ch: TrignoCommandChannel
                                   ) -> tuple[list[int], dict[int, bool | None]]:
        """Without PAIRED?: the slots whose ACTIVE? is YES hold a (paired, active) sensor."""
        replies = {slot: await ch.command(f"SENSOR {slot} ACTIVE?", check=False)
                   for slot in range(1, N_SLOTS + 1)}
        if all(is_rejection(r) for r in replies.values()):
            raise DeviceProtocolError(self.name, "the server offers neither PAIRED? nor "
                                      "ACTIVE?: cannot tell which slots hold a sensor")
        paired = [slot for slot, r in replies.items() if maybe_yes_no(r)]
        active: dict[int, bool | None] = dict.fromkeys(paired, True)
        self.check_roles(paired, active, "ACTIVE? not YES")
        return paired, active

    def check_roles(self, paired: list[int], active: dict[int, bool | None] | None,
                    unpaired_reply: str) -> None:
        """Every slot the caller uses must hold a paired, active sensor (``active`` None: the
        server does not say); the error names every slot that does not."""
        problems = []
        for slot, role in sorted(self.roles.items()):
            if slot not in paired:
                problems.append(f"slot {slot} ({role}): no paired sensor there "
                                f"(SENSOR {slot} {unpaired_reply})")
            elif active is not None and active.get(slot) is not True:
                said = "NO" if active.get(slot) is False else "no clear answer"
                problems.append(f"slot {slot} ({role}): its sensor is paired but not active "
                                f"(SENSOR {slot} ACTIVE? {said}): switched off, charging, flat "
                                f"or out of range")
        if problems:
            raise SensorMismatch(self.name, "; ".join(problems) + ". Pair and switch on the "
                              "sensors in the Trigno Control Utility, or correct the slots in "
                              "the configuration")

    async def query(self, ch: TrignoCommandChannel, banner: str,
                    version: str | None, master: bool | None = None) -> TrignoInfo:
        """Pairing, then every paired active sensor, the frame and the rates."""
        all_paired, active = await self.pairing(ch)
        inactive = tuple(s for s in all_paired if s in active and active[s] is not True)
        for slot in inactive:  # its answers to further queries would be garbage
            log.info("%s: slot %d is paired but its sensor is not active (not used)",
                     self.name, slot)
        paired = [s for s in all_paired if s not in inactive]
        sensors = [await self._sensor(ch, slot, active.get(slot)) for slot in paired]
        if not paired:
            log.warning("%s: no sensor is paired with the base station", self.name)

        frame = await _optional_float(ch, "FRAME INTERVAL?")
        spf_emg = await _optional_int(ch, "MAX SAMPLES EMG?")
        spf_aux = await _optional_int(ch, "MAX SAMPLES AUX?")
        ch_rate = None
        if paired:
            ch_rate = await _optional_float(ch, f"SENSOR {paired[0]} CHANNEL 1 RATE?")
        bc = await _optional_bool(ch, "BACKWARDS COMPATIBILITY?")
        up = await _optional_bool(ch, "UPSAMPLING?")
        endian = await ch.optional("ENDIANNESS?")
        byteorder = ">" if endian is not None and "BIG" in endian.upper() else "<"

        emg_rate = self._emg_rate(frame, spf_emg, ch_rate, paired)
        aux_rate = spf_aux / frame if frame and spf_aux and frame > 0 else None
        imu_sensor = next((x for x in sensors if x.slot == self.wrist_imu), None)
        if self.open_aux and aux_rate is None and imu_sensor is not None:
            n_emg = imu_sensor.emg_channels or 1
            aux_rate = await _optional_float(
                ch, f"SENSOR {imu_sensor.slot} CHANNEL {n_emg + 1} RATE?")
        if bc is False:
            log.warning("%s: backwards compatibility is OFF: sensors may use several slots "
                        "(STARTINDEX); this driver assumes one slot per sensor", self.name)
        return TrignoInfo(banner, version, tuple(sensors), frame, spf_emg, spf_aux, emg_rate,
                          aux_rate, ch_rate, byteorder, bc, up,
                          self.imu_layout_for(imu_sensor), master, inactive)

    async def _sensor(self, ch: TrignoCommandChannel, slot: int,
                      active: bool | None) -> SensorInfo:
        """A paired, active sensor's type, mode, channel counts (and units of the IMU's AUX
        channels)."""
        typ = (await ch.optional(f"SENSOR {slot} TYPE?") or "?").strip()
        mode = await _optional_int(ch, f"SENSOR {slot} MODE?")
        n_emg = await _optional_int(ch, f"SENSOR {slot} EMGCHANNELCOUNT?")
        n_aux = await _optional_int(ch, f"SENSOR {slot} AUXCHANNELCOUNT?")
        units: tuple[str, ...] = ()
        if slot == self.wrist_imu and n_aux:
            first = (n_emg or 0) + 1
            got = [await ch.optional(f"SENSOR {slot} CHANNEL {m} UNITS?")
                   for m in range(first, first + n_aux)]
            if all(u is not None for u in got):
                units = tuple(u for u in got if u is not None)
        return SensorInfo(slot, typ, mode, n_emg, n_aux, units, active)

    def _emg_rate(self, frame: float | None, spf_emg: int | None, ch_rate: float | None,
                  paired: list[int]) -> float:
        """The EMG port's sample rate: samples per frame over the frame interval, else the
        first sensor's channel rate."""
        port_rate = spf_emg / frame if frame and spf_emg and frame > 0 else None
        emg_rate = port_rate or ch_rate
        if not emg_rate or emg_rate <= 0:
            raise DeviceProtocolError(self.name, "cannot determine the EMG sample rate (FRAME "
                              "INTERVAL?, MAX SAMPLES EMG? and CHANNEL RATE? all refused)")
        if port_rate and ch_rate and abs(port_rate - ch_rate) > 0.01 * port_rate:
            log.warning("%s: EMG port rate %.3f Hz (MAX SAMPLES EMG / FRAME INTERVAL) differs "
                        "from sensor %d's channel rate %.3f Hz; timing uses the port rate",
                        self.name, port_rate, paired[0], ch_rate)
        return emg_rate

    def imu_layout_for(self, sensor: SensorInfo | None) -> ImuLayout | None:
        """Where the wrist IMU's signals sit in its AUX block: forced by ``imu_layout``, else
        from its units, its mode, its channel count (None: no roll)."""
        if self.wrist_imu is None:
            return None
        if self.port_set == "legacy":
            return ImuLayout(acc=0)
        forced = {"quaternion": ImuLayout(quaternion=0), "imu": IMU_9DOF,
                  "acc": ImuLayout(acc=0), "gyro": ImuLayout(gyro=0)}
        if self.imu_layout in forced:
            return forced[self.imu_layout]
        if sensor is None:
            log.warning("%s: the wrist IMU (slot %d) is not paired: no roll", self.name,
                        self.wrist_imu)
            return None
        if sensor.aux_units:
            layout = imu_layout_from_units(sensor.aux_units)
            if layout.kind != "none":
                return layout
        if sensor.mode in ORIENTATION_MODES:
            return ImuLayout(quaternion=0)
        if sensor.aux_channels == 0:
            log.warning("%s: the wrist IMU (slot %d, mode %s) streams no AUX channels: no "
                        "roll", self.name, sensor.slot, sensor.mode)
            return None
        if sensor.mode is not None and 4 <= sensor.mode <= 7:  # EMG + gyroscope
            return ImuLayout(gyro=0)
        return IMU_9DOF


async def _optional_int(ch: TrignoCommandChannel, text: str) -> int | None:
    v = await _optional_float(ch, text)
    return None if v is None else round(v)


async def _optional_float(ch: TrignoCommandChannel, text: str) -> float | None:
    reply = await ch.optional(text)
    if reply is None:
        return None
    try:
        return parse_number(reply)
    except ValueError:
        log.warning("%s: %s replied %r (ignored)", ch.name, text, reply)
        return None


async def _optional_bool(ch: TrignoCommandChannel, text: str) -> bool | None:
    reply = await ch.optional(text)
    if reply is None:
        return None
    try:
        return yes_no(reply)
    except ValueError:
        return None
