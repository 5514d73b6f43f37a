"""Velocity commands as position goals: the bounded look-ahead of the Bento Arm driver.

The servos stay in joint (1.0) / position (2.0, Operating Mode 3) mode. Velocity v sets the
goal to present position + v x `lookahead_s` (default 0.12 s, a few ticks; at least one
tick), clamped to the limits, and the speed (1.0 Moving Speed, 0.114 rpm/unit; 2.0 Profile
Velocity, 0.229 rpm/unit) to |v|. Re-set every tick, the goal is never reached while
commands arrive, so motion is continuous; when they stop (the process is killed, crashes or
stalls) each joint stops by itself within |v| x `lookahead_s` of travel. (brachIOplexus sets
the goal to the joint limit instead; a dead controller then lets every moving joint run on
to its limit, since a 1.0 servo has no watchdog.) A stop sets the goal to the present
position. **Speed 0 means full speed on both protocols, so this driver never writes it**: a
|v| that rounds to 0 units is a stop, and a stop carries the joint's speed bound (a slow
speed while the joint is outside its limits, so it creeps back in). Commands are clamped
again here: NaN/inf -> 0, |v| <= min(joint.max_velocity, max_velocity), no goal past a
limit, no motion past a limit.

`GoalPlanner` turns one joint's bounded velocity into (goal ticks, speed units).
"""

from __future__ import annotations

from dataclasses import dataclass

from .servo import ServoState
from .units import RAD_PER_TICK, Units

__all__ = ["GoalPlanner"]


@dataclass(frozen=True)
class GoalPlanner:
    """Goals and speeds for one protocol's `units`; `lookahead_s` [s] how far ahead a
    moving joint's goal lies, `torque_on_speed` [rad/s] the slow speed of a gentle stop."""

    units: Units
    lookahead_s: float
    torque_on_speed: float

    def speed(self, s: ServoState, rad_s: float) -> int:
        """Speed units for |rad_s|, rounded, capped; 0 stays 0 (the caller stops)."""
        return min(round(self.units.speed_units(rad_s)), s.max_units)

    def _stop_speed(self, s: ServoState, bound: float, slow: bool) -> int:
        rad_s = self.torque_on_speed if slow else bound
        # Never 0: that is full speed.
        return max(1, self.speed(s, rad_s))

    def stop(self, s: ServoState, bound: float, *, slow: bool = False) -> tuple[int, int]:
        """Goal at the present position (clamped into the limits), a non-zero speed: the
        joint's speed `bound` [rad/s], or the slow one if asked, outside the limits or
        after a missed read."""
        assert s.ticks is not None
        outside = not s.lo <= s.ticks <= s.hi
        goal = min(max(s.ticks, s.lo), s.hi)
        return goal, self._stop_speed(s, bound, slow or outside or s.missed > 0)

    def lookahead_ticks(self, servo_v: float) -> int:
        """How far ahead of the present position a goal for `servo_v` [rad/s] lies: where
        the joint would be `lookahead_s` from now (at least one tick)."""
        return max(1, round(abs(servo_v) * self.lookahead_s / RAD_PER_TICK))

    def command(self, s: ServoState, v: float, bound: float) -> tuple[int, int]:
        """(goal ticks, speed units) for joint velocity `v` [rad/s], already bounded.

        The goal is a bounded look-ahead, present position + v x `lookahead_s` clamped to
        the limits, not the limit itself: re-set every tick it is never reached while
        commands arrive, and when they stop (the process died or stalled) the joint stops
        there by itself, within `lookahead_s` of travel."""
        if s.missed > 0 or s.ticks is None:
            return self.stop(s, bound, slow=True)  # hold where it was last seen, gently
        servo_v = v * s.joint.direction  # + = increasing ticks (CCW)
        units = self.speed(s, servo_v)
        if units == 0:
            return self.stop(s, bound)  # too slow to express: stop, never write 0 (full speed)
        ahead = self.lookahead_ticks(servo_v)
        goal = min(max(s.ticks + (ahead if servo_v > 0 else -ahead), s.lo), s.hi)
        if (goal - s.ticks) * servo_v <= 0:
            return self.stop(s, bound)  # at (or past) the limit in the direction of motion
        return goal, units
