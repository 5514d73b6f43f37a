"""The one configuration file: its schema (frozen dataclasses), loading and validation,
rendering (config.toml and the README's table) and reloading while the daemon runs."""

from daemon.config.schema import (
    ArmConfig,
    Config,
    ConfigError,
    DaemonConfig,
    EmgConfig,
    dump_toml,
    from_mapping,
    load,
    markdown_table,
    render_toml,
    schema_rows,
    to_mapping,
)

__all__ = ["ArmConfig", "Config", "ConfigError", "DaemonConfig", "EmgConfig", "dump_toml",
           "from_mapping", "load", "markdown_table", "render_toml", "schema_rows", "to_mapping"]
