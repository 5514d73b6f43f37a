"""In-process fake devices for fast daemon tests: an arm, a Trigno EMG stream and a glove.

* :mod:`.device` — :class:`~.device.FakeDevice`, the connection state and fault injection
  they share; :mod:`.arm` — :class:`~.arm.FakeArm`; :mod:`.streams` — the streams on a
  sample grid, :class:`~.streams.FakeEmg` and :class:`~.streams.FakeGlove`;
  :mod:`.config` — :func:`~.config.fakes_from_config`, the three built from a configuration.

They implement :class:`~drivers.base.ArmDriver`, :class:`~drivers.base.EmgDriver` and
:class:`~drivers.base.GloveDriver` with no sockets, ptys or threads (the wire-level simulators
in ``drivers/sim`` exercise the codecs and transports; these exercise the daemon). The EMG and
the glove are fed by the one :class:`~drivers.sim.person.VirtualPerson`, so the movement they
show is the same one the demonstration generator and the wire simulators show.

Time
----
Every fake takes a ``clock`` (default ``time.monotonic``) and a ``sleep`` coroutine function
(default ``asyncio.sleep``), the same injection the daemon's scheduler uses, so a test can run
them on a fake clock. Waits are on absolute deadlines and re-check the clock after every sleep
(a sleep may wake early); nothing blocks the event loop.

The streams live on a sample grid anchored at ``start_t`` (a clock time; default: the clock
at the first ``connect()``), which is also the virtual person's ``t = 0``: sample ``i`` of the
EMG is taken at clock time ``start_t + i / rate`` and person time ``i / rate`` (so its noise
is the same as the demonstration generator's), glove record ``k`` at ``start_t + k / rate``.
A stream begins at ``connect()`` with the first whole frame that starts after it and never
delivers a frame before its last sample is due. After a disconnection it resumes on the same
grid, so the frames missed show up as a gap in ``EmgBlock.first_index``.

With ``realtime=False`` the streams ignore the clock after ``connect()``: each ``read()``
returns the next frame at once and the stream's virtual time advances by one frame, which
makes long EMG or glove sequences fast and deterministic.

Fault injection (all fakes)
---------------------------
``fail_next(n, kind)`` makes the next ``n`` transactions raise the ``DeviceError`` of that
``kind`` (``drivers.base.error_class``);
``vanish()`` makes every call except ``close()`` raise ``DeviceDisconnected``
(a pending wait is woken and raises too) until ``restore()`` and a new ``connect()``;
``stall(seconds)`` makes transactions hang (a hung bus, a stalled stream). Any call before
``connect()`` (or after ``close()``) raises ``DeviceDisconnected``.
"""

from .arm import FakeArm
from .config import fakes_from_config
from .streams import GLOVE_RAW_GAIN, GLOVE_RAW_OFFSET, FakeEmg, FakeGlove

__all__ = [
    "GLOVE_RAW_GAIN",
    "GLOVE_RAW_OFFSET",
    "FakeArm",
    "FakeEmg",
    "FakeGlove",
    "fakes_from_config",
]
