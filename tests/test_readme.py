"""The README is the user's manual: its configuration table is generated from the schema and
its two set-up commands are the ones CI runs."""

import re
from pathlib import Path

from daemon.config import markdown_table

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_configuration_table_matches_the_schema() -> None:
    block = re.search(r"<!-- config-table:start -->\n(.*?)\n<!-- config-table:end -->", README,
                      re.S)
    assert block, "README lacks the generated configuration table"
    assert block.group(1) == markdown_table(), (
        "README configuration table is stale: run `python -m daemon.config`")


def test_readme_opens_with_the_two_setup_commands() -> None:
    blocks = re.findall(r"```sh\n(.*?)\n```", README, re.S)
    assert len(blocks) >= 2
    install_run, install_test = blocks[0], blocks[1]
    assert "pip install" in install_run and "bento-lfd" in install_run
    assert "pip install" in install_test and "pytest" in install_test
    ci = (ROOT / ".ci" / "run").read_text()
    assert "```sh" in ci  # CI extracts the commands from the README rather than copying them
