"""Configuration: defaults, the shipped config.toml, and errors that name the key."""

import dataclasses
import math
from pathlib import Path

import pytest

from daemon.config import Config, ConfigError, from_mapping, load, schema_rows, to_mapping

ROOT = Path(__file__).resolve().parents[3]


def test_shipped_config_equals_embedded_defaults() -> None:
    assert load(ROOT / "config.toml") == Config()


def test_shipped_config_names_every_key() -> None:
    text = (ROOT / "config.toml").read_text()
    for key, *_ in schema_rows():
        table, name = key.rsplit(".", 1)
        assert f"[{table}]" in text, table
        assert f"\n{name} = " in text, key


def test_bento_joint_defaults_from_the_design() -> None:
    c = Config()
    want = {"shoulder": (1.577, 4.714), "elbow": (2.737, 3.942), "wrist_rot": (1.577, 4.714),
            "wrist_flex": (1.212, 5.105), "hand": (2.958, 4.295)}
    for name, (lo, hi) in want.items():
        assert c.joint_limits(name) == (lo, hi)
    assert [c.arm.joints.get(n).id for n in c.arm.joints.names()] == [1, 2, 3, 4, 5]
    assert (c.daemon.tick_s, c.daemon.action_hold_s, c.safety.max_velocity) == (0.04, 0.075, 2.0)
    assert c.policy.joints == ["wrist_flex", "wrist_rot", "hand"]
    p = c.policy
    assert (p.tilings, p.resolutions, p.memory, p.gamma, p.lambda_) == (25, [4, 8], 2048, 0.96, 0.7)
    assert (p.alpha_v, p.alpha_mu, p.alpha_sigma_ratio, p.sigma_min) == (0.1, 0.02, 0.25, 0.01)


def test_partial_file_keeps_other_defaults(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text("[safety]\nmax_velocity = 1.0\n[arm.joints.hand]\nmax_rad = 4.0\n")
    c = load(f)
    assert c.safety.max_velocity == 1.0
    assert c.joint_limits("hand") == (2.958, 4.0)
    assert c.joint_limits("elbow") == Config().joint_limits("elbow")
    assert c.velocity_bound("hand") == 1.0


@pytest.mark.parametrize("table, key", [
    ({"daemon": {"tick": 0.04}}, "daemon.tick"),
    ({"bogus": {}}, "bogus"),
    ({"arm": {"joints": {"knee": {"id": 9}}}}, "arm.joints.knee"),
    ({"arm": {"joints": {"hand": {"min": 3}}}}, "arm.joints.hand.min"),
])
def test_unknown_keys_are_named(table: dict, key: str) -> None:
    with pytest.raises(ConfigError, match=rf"{key}: unknown key"):
        from_mapping(table)


@pytest.mark.parametrize("table, key", [
    ({"daemon": {"tick_s": "fast"}}, "daemon.tick_s"),
    ({"safety": {"max_velocity": True}}, "safety.max_velocity"),
    ({"arm": {"baud": 1.5}}, "arm.baud"),
    ({"policy": {"memory": 2048.0}}, "policy.memory"),
    ({"policy": {"joints": "hand"}}, "policy.joints"),
    ({"emg": {"biceps": [1, "two"]}}, r"emg.biceps\[1\]"),
    ({"daemon": "x"}, "daemon"),
])
def test_wrong_types_are_named(table: dict, key: str) -> None:
    with pytest.raises(ConfigError, match=rf"{key}: must be"):
        from_mapping(table)


@pytest.mark.parametrize("table, key", [
    ({"daemon": {"tick_s": 0}}, "daemon.tick_s"),
    ({"daemon": {"tick_s": -0.04}}, "daemon.tick_s"),
    ({"safety": {"max_velocity": 0.0}}, "safety.max_velocity"),
    ({"safety": {"max_velocity": math.inf}}, "safety.max_velocity"),
    ({"arm": {"joints": {"elbow": {"min_rad": 3.9, "max_rad": 3.0}}}}, "arm.joints.elbow.min_rad"),
    ({"arm": {"joints": {"elbow": {"min_rad": 3.0, "max_rad": 3.0}}}}, "arm.joints.elbow.min_rad"),
    ({"arm": {"joints": {"hand": {"max_rad": 7.0}}}}, "arm.joints.hand.max_rad"),
    ({"arm": {"joints": {"hand": {"id": 1}}}}, "arm.joints.shoulder.id"),
    ({"arm": {"protocol": 3}}, "arm.protocol"),
    ({"policy": {"resolutions": [4, 0]}}, "policy.resolutions"),
    ({"policy": {"resolutions": []}}, "policy.resolutions"),
    ({"policy": {"memory": 0}}, "policy.memory"),
    ({"policy": {"memory": 40}}, "policy.memory"),
    ({"policy": {"joints": ["elbow"]}}, "policy.joints"),
    ({"policy": {"joints": ["knee"]}}, r"policy.joints\[0\]"),
    ({"policy": {"gamma": 1.5}}, "policy.gamma"),
    ({"daemon": {"action_hold_s": 0.01}}, "daemon.action_hold_s"),
    ({"emg": {"tau": 0}}, "emg.tau"),
    ({"emg": {"triceps": [1]}}, "emg.triceps"),
    ({"emg": {"mvc": 0.0, "rest": 0.0}}, "emg.mvc"),
    ({"targets": {"hand_closed_rad": 3.0}}, "targets.hand_closed_rad"),
])
def test_impossible_values_are_named(table: dict, key: str) -> None:
    with pytest.raises(ConfigError, match=key):
        from_mapping(table)


def test_file_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[daemon\ntick_s = ")
    with pytest.raises(ConfigError, match=r"bad.toml: not valid TOML"):
        load(bad)
    wrong = tmp_path / "wrong.toml"
    wrong.write_text("[daemon]\ntick_s = 0\n")
    with pytest.raises(ConfigError, match=r"wrong.toml: daemon.tick_s: must be within"):
        load(wrong)


def test_config_is_frozen() -> None:
    c = Config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.safety.max_velocity = 5.0  # type: ignore[misc]


def test_to_mapping_round_trips() -> None:
    c = from_mapping({"policy": {"lambda": 0.5}, "safety": {"max_velocity": 1.5}})
    assert from_mapping(to_mapping(c)) == c
    assert to_mapping(c)["policy"]["lambda"] == 0.5


def test_shipped_config_is_rendered_from_the_schema() -> None:
    from daemon.config import render_toml

    assert (ROOT / "config.toml").read_text() == render_toml(), (
        "config.toml is stale: run `python -m daemon.config` at the repository root")


def test_dump_toml_reads_back_to_an_equal_config(tmp_path: Path) -> None:
    from daemon.config import dump_toml

    c = from_mapping({
        "daemon": {"state_dir": 'odd "dir" \\ with\ttab', "event_loop": "asyncio"},
        "arm": {"driver": "dynamixel", "port": "/dev/pts/7", "protocol": 2,
                "timeout_margin_s": 0.012, "joints": {"elbow": {"min_rad": 2.8}}},
        "emg": {"driver": "trigno", "command_port": 40001, "biceps": [6, 7],
                "forearm_axis": [0.0, 1.0, -0.5]},
        "policy": {"lambda": 0.5, "joints": ["hand"], "trace_cutoff": 1e-12},
        "safety": {"max_velocity": 1.0 / 3.0},
    })
    for cfg in (Config(), c):
        path = tmp_path / "dumped.toml"
        path.write_text(dump_toml(cfg, ["a header", ""]), encoding="utf-8")
        assert load(path) == cfg
    assert dump_toml(c).count("[arm]\n") == 1


# Values the schema used to accept that broke the daemon later or turned a safety function
# off: each is refused at load (and so at reload) with the key and the bound named.
@pytest.mark.parametrize("table,key,bound", [
    ({"elbow": {"deadband": 1.0}}, "elbow.deadband", "no effort could move the elbow"),
    ({"daemon": {"tick_s": 0.002}}, "daemon.tick_s", "0.01"),
    ({"daemon": {"tick_s": 0.02, "action_hold_s": 0.015}}, "daemon.action_hold_s", ">="),
    ({"safety": {"max_velocity": 1e9}}, "safety.max_velocity", "no-load speed"),
    ({"arm": {"joints": {"hand": {"max_velocity": 50.0}}}}, "arm.joints.hand.max_velocity",
     "no-load speed"),
    ({"safety": {"emg_stale_s": 1e9}}, "safety.emg_stale_s", "unwatched"),
    ({"safety": {"arm_stale_s": 1e9}}, "safety.arm_stale_s", "unwatched"),
    ({"safety": {"target_stale_s": 1e9}}, "safety.target_stale_s", "2"),
    ({"safety": {"arm_stale_s": 0.02}}, "safety.arm_stale_s", "one tick"),
    ({"arm": {"temperature_error_c": 1e9}}, "arm.temperature_error_c", "Temperature Limit"),
    ({"policy": {"memory": 10 ** 15}}, "policy.memory", "float64"),
    ({"policy": {"tilings": 10 ** 6}}, "policy.tilings", "128"),
    ({"arm": {"joints": {"hand": {"id": 300}}}}, "arm.joints.hand.id", "reserved"),
    ({"arm": {"baud": 123456}}, "arm.baud", "Protocol 1"),
    ({"arm": {"protocol": 2, "baud": 2250000}}, "arm.baud", "Protocol 2"),
    ({"arm": {"driver": "canopen", "can_bitrate": 7}}, "arm.can_bitrate", "1000000"),
    ({"glove": {"baud": 1}}, "glove.baud", "115200"),
    ({"arm": {"watchdog_s": 0.005}}, "arm.watchdog_s", "switch it off"),
    ({"arm": {"watchdog_s": 3.0}}, "arm.watchdog_s", "1..127"),
    ({"arm": {"watchdog_s": 0.06}}, "arm.watchdog_s", "two ticks"),
    ({"arm": {"lookahead_s": 0.05}}, "arm.lookahead_s", "two ticks"),
    ({"arm": {"lookahead_s": 2.0}}, "arm.lookahead_s", "run on"),
    ({"emg": {"stale_timeout_s": 1e9}}, "emg.stale_timeout_s", "10"),
    ({"policy": {"checkpoint_s": -1.0}}, "policy.checkpoint_s", "3600"),
])
def test_values_beyond_what_the_hardware_allows_are_refused(table: dict, key: str,
                                                            bound: str) -> None:
    with pytest.raises(ConfigError, match=key) as info:
        from_mapping(table)
    assert bound in str(info.value)


def test_a_byte_order_mark_is_accepted(tmp_path: Path) -> None:
    plain, bom = tmp_path / "plain.toml", tmp_path / "bom.toml"
    plain.write_text("[elbow]\ngain = 1.5\n", encoding="utf-8")
    bom.write_text("[elbow]\ngain = 1.5\n", encoding="utf-8-sig")  # as Notepad saves it
    assert bom.read_bytes().startswith(b"\xef\xbb\xbf")
    assert load(bom).elbow == load(plain).elbow


def test_an_oversized_file_is_refused_without_parsing(tmp_path: Path) -> None:
    huge = tmp_path / "huge.toml"
    huge.write_text("# padding\n" * 200_000)  # 2 MB of comments: valid TOML, not a config
    with pytest.raises(ConfigError, match="larger than 1024 KiB"):
        load(huge)


@pytest.mark.parametrize("seconds", [0.0, 0.005, 0.01, 0.011, 0.02, 0.03, 0.07, 0.079, 0.08,
                                     0.09, 0.1, 1.0, 2.53, 2.54, 2.549, 2.55, 2.56, 3.0])
def test_watchdog_units_match_the_driver(seconds: float) -> None:
    """arm.watchdog_s is checked with the driver's own rounding to 20 ms units: whatever the
    configuration accepts, the driver arms as 1..127 units (never 0, which is "off")."""
    from drivers.dynamixel.arm import BentoArm, watchdog_units

    units = watchdog_units(seconds)
    try:
        cfg = from_mapping({"arm": {"watchdog_s": seconds}})
    except ConfigError as exc:
        assert "arm.watchdog_s" in str(exc)
        assert not 1 <= units <= 127 or units * 0.02 < 2 * Config().daemon.tick_s
        return
    assert 1 <= units <= 127 and units * 0.02 >= 2 * cfg.daemon.tick_s
    BentoArm(cfg.arm.port, protocol=2, watchdog_s=cfg.arm.watchdog_s)  # accepted there too


@pytest.mark.parametrize("seconds", [0.01, 0.079, 0.08, 0.12, 0.5, 0.51])
def test_lookahead_reaches_the_driver(seconds: float) -> None:
    from daemon.devices.registry import build

    try:
        cfg = from_mapping({"arm": {"driver": "dynamixel", "lookahead_s": seconds}})
    except ConfigError as exc:
        assert "arm.lookahead_s" in str(exc) and not 0.08 <= seconds <= 0.5
        return
    assert build("arm", cfg).lookahead_s == seconds
