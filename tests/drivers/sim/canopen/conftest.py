"""The `make_rig` fixture of the simulated-drive tests."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

# The shared client (canopen_sim_client.py) is imported by the tests beside this file.
sys.path.insert(0, str(Path(__file__).parent))

from canopen_sim_client import Client, Rig, new_channel

from drivers.sim.canopen.simulator import CanDriveSimulator
from drivers.sim.canopen.spec import DriveSpec


@pytest.fixture
def make_rig() -> Iterator[Callable[..., Rig]]:
    made: list[Rig] = []

    def make(*specs: DriveSpec, **kwargs: object) -> Rig:
        channel = new_channel()
        client = Client(channel)  # first, so it sees the boot-up messages
        sim = CanDriveSimulator(specs or (DriveSpec(1),), channel=channel, **kwargs)
        made.append((sim, client))
        sim.start()
        return sim, client

    yield make
    for sim, client in made:
        sim.stop()
        client.close()

