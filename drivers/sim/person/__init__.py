"""The virtual person: one model of a user doing bicep curls, shared by every simulator.

The person repeats bicep curls with both arms, as in Phase I of the paper (§II): the *control
arm* carries the EMG sensors (biceps, triceps) whose signals drive the robot elbow, and the
*training arm* wears the glove and the wrist IMU and shows the wrist and hand pose the robot
should copy. Every output is a **pure function of (seed, time)**: evaluate it at any array of
times, in any order or chunking, from any process, and the values are the same. That is what
lets the tick-rate demonstration generator, the Trigno simulator and the glove simulator,
started with the same seed and start time, show one and the same movement.

Time ``t`` is in seconds since the person's epoch (``t < 0`` is rest). Angles are radians,
EMG is volts. Nothing here imports ``daemon`` or ``policy``; the outputs are plain arrays.

* :mod:`.virtual_person` — :class:`~.virtual_person.VirtualPerson`: the EMG of the control
  arm, the instructions it follows, the training arm's pose;
* :mod:`.curl` — the curl schedule (:class:`~.curl.CurlSchedule`) every output follows;
* :mod:`.params` — :class:`~.params.PersonParams`, and the hash streams of the person's
  random quantities;
* :mod:`.hashed_random` — the counter-based random values they are drawn from (the
  simulators draw their own noise from it too).
"""

from .curl import MAX_TIME_S, Curl
from .hashed_random import hashed_normal, hashed_uniform
from .params import PersonParams
from .virtual_person import GLOVE_18, GLOVE_22, MUSCLES, TASKS, Activation, Pose, VirtualPerson

__all__ = [
    "GLOVE_18",
    "GLOVE_22",
    "MAX_TIME_S",
    "MUSCLES",
    "TASKS",
    "Activation",
    "Curl",
    "PersonParams",
    "Pose",
    "VirtualPerson",
    "hashed_normal",
    "hashed_uniform",
]
