"""The command line of the drive simulator (`bento-lfd simulate arm` for CANopen)."""

from __future__ import annotations

import pytest
from canopen_sim_client import Client, boot_ups, new_channel

from drivers.sim.canopen import cli


def test_main_serves_until_done(capsys: pytest.CaptureFixture[str]) -> None:
    channel = new_channel()
    client = Client(channel)
    try:
        rc = cli.main(["--channel", channel, "--nodes", "1,2",
                       "--node", "7:100:-500:500:2000", "--duration", "0.2"])
        assert rc == 0
        out = capsys.readouterr().out
        assert out.count("\n") == 1
        assert "drives 1,2,7 " in out and channel in out
        assert sorted(boot_ups(client.drain(0.05))) == [1, 2, 7]
    finally:
        client.close()
    with pytest.raises(SystemExit) as exc:
        cli.main(["--node", "1:2"])
    assert exc.value.code == 2
    with pytest.raises(SystemExit):
        cli.main(["--nodes", "1,200"])
