"""Every recording and every weights file says which bento-lfd made it: the package version,
and the git commit when it ran from a checkout (what a clinician reports with a problem)."""

from __future__ import annotations

from importlib import metadata
from pathlib import Path

from daemon_kit import make_cfg, make_daemon, run_with

from daemon import git_commit, version_string
from daemon.core import learners
from daemon.core.controller import Mode
from daemon.recording.reader import read_session

ROOT = Path(__file__).resolve().parents[2]


def test_the_commit_is_read_from_the_checkout() -> None:
    commit = git_commit()
    if (ROOT / ".git").exists():
        head = (ROOT / ".git" / "HEAD").read_text().strip()
        assert commit is not None and len(commit) == 40 and int(commit, 16) >= 0
        if not head.startswith("ref:"):
            assert commit == head
    assert version_string().startswith(metadata.version("bento-lfd"))


async def test_recordings_and_weights_name_the_version(tmp_path: Path) -> None:
    cfg = make_cfg(tmp_path, learning={"learner": "online"})
    weights = tmp_path / "w.npz"
    daemon, _ = make_daemon(cfg, Mode.LEARN, 1.5, tmp_path, weights=weights)
    await run_with(daemon)
    versions = read_session(tmp_path / "rec").manifest["versions"]
    assert versions["bento-lfd"] == metadata.version("bento-lfd")
    assert versions["git_commit"] == git_commit()
    _, meta = learners.load(weights, learners.setup_from_config(cfg))
    assert meta["software"]["bento-lfd"] == metadata.version("bento-lfd")
    assert meta["software"]["git_commit"] == git_commit()
