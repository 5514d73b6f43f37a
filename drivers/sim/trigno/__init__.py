"""The simulated Delsys Trigno base station (the SDK TCP server of the Trigno Control Utility).

* :mod:`.server` — :class:`~.server.TrignoSimulator` (listening ports, connections, the
  person) and the command line ``python -m drivers.sim.trigno.server``;
* :mod:`.commands` — the command port's state machine and the documented rules it keeps;
* :mod:`.frames` — what the data ports carry, from the virtual person;
* :mod:`.streams` — the data ports while started: timing, split writes, faults.
"""
