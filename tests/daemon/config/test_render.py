"""Rendering: the shipped config.toml and dump_toml, both from the schema."""

from pathlib import Path

from daemon.config import Config, from_mapping, load, schema_rows

ROOT = Path(__file__).resolve().parents[3]


def test_shipped_config_equals_embedded_defaults() -> None:
    assert load(ROOT / "config.toml") == Config()

def test_shipped_config_names_every_key() -> None:
    text = (ROOT / "config.toml").read_text()
    for key, *_ in schema_rows():
        table, name = key.rsplit(".", 1)
        assert f"[{table}]" in text, table
        assert f"\n{name} = " in text, key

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
