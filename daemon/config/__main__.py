"""`python -m daemon.config` (at the repository root): rewrite config.toml and the README's
configuration table from the schema."""

from daemon.config.render import main

main()
