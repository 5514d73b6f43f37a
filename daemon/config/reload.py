"""SIGHUP (`systemctl reload`): which configuration changes may apply to a running daemon.

Only changes that cannot surprise the person wearing the arm apply at once: gains and
deadbands, logging, and limits that get *narrower* (a lower velocity bound, a smaller joint
range, shorter stale-data timeouts). Anything else — devices, the learner's tile coder or
state ranges, a wider limit — needs a restart; it is refused with a log line naming the key,
and the running value stays.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

from daemon.config import Config, ConfigError, from_mapping, to_mapping


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _any(_old: Any, _new: Any) -> str | None:
    return None


def _not_higher(old: Any, new: Any) -> str | None:
    return None if new <= old else "it may only be lowered at run time"


def _not_lower(old: Any, new: Any) -> str | None:
    return None if new >= old else "it may only be raised at run time (a narrower range)"


def _rule(key: str) -> Callable[[Any, Any], str | None] | None:
    if key in ("elbow.gain", "elbow.deadband", "daemon.log_level") \
            or key.startswith("dashboard."):  # read by `bento-lfd dashboard`, not the daemon
        return _any
    if key in ("safety.max_velocity", "safety.emg_stale_s", "safety.arm_stale_s",
               "safety.target_stale_s"):
        return _not_higher
    if key.startswith("arm.joints."):
        leaf = key.rsplit(".", 1)[1]
        if leaf in ("max_rad", "max_velocity"):
            return _not_higher
        if leaf == "min_rad":
            return _not_lower
    return None


def reload_config(running: Config, new: Config) -> tuple[Config, list[tuple[str, str]]]:
    """The configuration to run with now, and the (key, reason) of every change refused."""
    old_flat = _flat(to_mapping(running))
    new_flat = _flat(to_mapping(new))
    accepted: dict[str, Any] = {}
    refused: list[tuple[str, str]] = []
    for key, value in new_flat.items():
        before = old_flat.get(key)
        if value == before:
            continue
        rule = _rule(key)
        if rule is None:
            refused.append((key, "needs a restart"))
            continue
        problem = rule(before, value)
        if problem:
            refused.append((key, problem))
        else:
            accepted[key] = value
    if not accepted:
        return running, refused
    table = to_mapping(running)
    for key, value in accepted.items():
        node = table
        *path, leaf = key.split(".")
        for part in path:
            node = node[part]
        node[leaf] = value
    try:
        cfg = from_mapping(table, source=new.source, base=Config())
    except ConfigError as exc:  # e.g. a narrowed range that no longer holds a target
        return running, [*refused, ("(all)", f"the combination is invalid: {exc}")]
    return dataclasses.replace(cfg, source=running.source), refused
