"""The one configuration file: its schema (frozen dataclasses, `schema`), reading and
validating it (`load`), writing it out as config.toml and the README's table (`render`) and
reloading it while the daemon runs (`reload`)."""

from daemon.config.loader import ConfigError, from_mapping, load, to_mapping
from daemon.config.render import dump_toml, markdown_table, render_toml, schema_rows
from daemon.config.schema import ArmConfig, Config, DaemonConfig, EmgConfig

__all__ = ["ArmConfig", "Config", "ConfigError", "DaemonConfig", "EmgConfig", "dump_toml",
           "from_mapping", "load", "markdown_table", "render_toml", "schema_rows", "to_mapping"]
