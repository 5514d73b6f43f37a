"""What the daemon senses, turned into what the learners see: the training arm's pose mapped
to each learned joint's target."""

from __future__ import annotations

from daemon.config import Config
from policy.targets import TARGET_JOINTS, TargetMap


def target_map(cfg: Config) -> TargetMap:
    """The pose → target map of ``cfg.targets`` with the configured joint limits."""
    t = cfg.targets
    return TargetMap(
        limits={j: cfg.joint_limits(j) for j in TARGET_JOINTS},
        wrist_flex_offset=t.wrist_flex_offset,
        wrist_flex_gain=t.wrist_flex_gain,
        roll_offset=t.roll_offset,
        finger_closed_rad=t.finger_closed_rad,
        hand_open_rad=t.hand_open_rad,
        hand_closed_rad=t.hand_closed_rad,
    )
