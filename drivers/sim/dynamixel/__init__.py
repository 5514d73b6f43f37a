"""The simulated Bento Arm servo bus (Dynamixel MX servos on a pty).

* :mod:`.servo_bus` — `ServoBusSimulator` and `main` (``bento-lfd simulate arm``,
  ``python -m drivers.sim.dynamixel.servo_bus``);
* :mod:`.servo` — `SimServo`: one servo's control-table memory, access rules, motion,
  faults (documented rules 4-11);
* :mod:`.instructions` — `InstructionHandler`: who answers an instruction (rules 1-3);
* :mod:`.control_table` — the declarative control tables and models;
* :mod:`.pty_server` — `PtyServer`: the pty and its serving loops.
"""
