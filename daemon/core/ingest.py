"""The EMG and glove streams into the controller's inputs (and the recording).

Each `serve` runs while its device is connected (`daemon.core.supervision`), until the daemon
stops or the device fails (the exception goes to supervision). The first data after a connect
tells the fault policy the stream is back.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable

from daemon.core.device_faults import DeviceFaults
from daemon.core.inputs import GlovePose, Inputs
from daemon.core.telemetry import SessionRecording
from drivers.base import EmgDriver, GloveDriver
from policy.emg import EmgPipeline


class EmgIngest:
    """EMG blocks -> the pipeline's muscle levels and difference; the training wrist's roll."""

    def __init__(self, emg: EmgDriver, pipeline: EmgPipeline, inputs: Inputs,
                 faults: DeviceFaults, recording: SessionRecording | None,
                 stop: asyncio.Event) -> None:
        self.emg = emg
        self.pipeline = pipeline
        self.inputs = inputs
        self.faults = faults
        self.recording = recording
        self.stop = stop

    async def serve(self) -> None:
        first = True
        while not self.stop.is_set():
            block = await self.emg.read()
            if first:
                self.faults.stream_back("emg")
                first = False
            diff = self.pipeline.process(block.emg)
            inp = self.inputs
            if diff.size:
                inp.emg_diff = float(diff[-1])
                inp.biceps, inp.triceps = self.pipeline.muscles
                inp.emg_t = block.t
            if block.roll is not None and math.isfinite(block.roll):
                inp.roll = float(block.roll)
                inp.roll_t = block.roll_t if block.roll_t is not None else block.t
            if self.recording is not None:
                self.recording.emg(block)
                if block.roll is not None:
                    self.recording.imu(inp.roll_t, inp.roll)


class GloveIngest:
    """Glove records -> the training arm's pose (`GlovePose`: wrist pitch, finger flexion)."""

    def __init__(self, glove: GloveDriver, pose: GlovePose, inputs: Inputs,
                 faults: DeviceFaults, recording: SessionRecording | None,
                 buzz: Callable[[str], None], stop: asyncio.Event) -> None:
        self.glove = glove
        self.pose = pose
        self.inputs = inputs
        self.faults = faults
        self.recording = recording
        self.buzz = buzz
        self.stop = stop

    async def serve(self) -> None:
        first = True
        while not self.stop.is_set():
            rec = await self.glove.read()
            if first:
                if self.recording is not None:
                    self.buzz("record_start")  # the wearer feels that recording has begun
                self.faults.stream_back("glove")
                first = False
            self.pose.read_into(self.inputs, rec.angles, rec.t)
            if self.recording is not None:
                self.recording.glove(rec)
