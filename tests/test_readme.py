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


def test_readme_names_no_path_outside_the_repository() -> None:
    # A clone has nothing beside it: no `../shared/`, no absolute paths into a workspace.
    assert not re.search(r"\.\./", README), "README points outside the repository"
    assert "/work/" not in README and "shared/seed" not in README


def test_the_files_the_readme_names_exist() -> None:
    for name in ("LICENSE", "CITATION.cff", "CHANGELOG.md", "config.toml", "packaging"):
        assert name in README, name
        assert (ROOT / name).exists(), name


def test_version_matches_the_package_metadata() -> None:
    import subprocess
    import sys
    from importlib import metadata

    out = subprocess.run([sys.executable, "-m", "daemon.app.cli", "--version"], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    version = metadata.version("bento-lfd")
    assert out.stdout.startswith(f"bento-lfd {version}")
    pyproject = (ROOT / "pyproject.toml").read_text()
    assert f'version = "{version}"' in pyproject
    assert 'license = "MIT"' in pyproject and 'license-files = ["LICENSE"]' in pyproject
    if (ROOT / ".git").exists():
        assert re.search(r" \(git [0-9a-f]{12}\)$", out.stdout.strip()), out.stdout
