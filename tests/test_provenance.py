"""Where a result came from: the commit recorded with every sweep row."""

import subprocess

from vmrrt.app import provenance


def test_git_commit_is_this_checkouts_head_and_the_environment_overrides_it(monkeypatch):
    root = subprocess.run(["git", "rev-parse", "--show-toplevel"], capture_output=True, text=True).stdout.strip()
    head = subprocess.run(["git", "-C", root, "rev-parse", "--short=12", "HEAD"], capture_output=True,
                          text=True).stdout.strip()
    monkeypatch.delenv("VMRRT_COMMIT", raising=False)
    provenance.git_commit.cache_clear()
    try:
        assert provenance.git_commit().split("+")[0] == head
        monkeypatch.setenv("VMRRT_COMMIT", "0123456789ab")
        provenance.git_commit.cache_clear()
        assert provenance.git_commit() == "0123456789ab"
    finally:
        provenance.git_commit.cache_clear()
