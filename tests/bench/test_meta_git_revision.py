"""The bench's results name the commit they came from, also when run from a linked git worktree."""

from pathlib import Path

from solenoid_bench.meta import git_revision

SHA_MAIN = "1" * 40
SHA_BRANCH = "2" * 40


def _main_repo(root: Path) -> Path:
    git = root / "main" / ".git"
    (git / "refs" / "heads").mkdir(parents=True)
    (git / "HEAD").write_text("ref: refs/heads/main\n")
    (git / "refs" / "heads" / "main").write_text(SHA_MAIN + "\n")
    (git / "packed-refs").write_text(f"# pack-refs with: peeled\n{SHA_BRANCH} refs/heads/feature\n")
    return git


def test_a_plain_repository_reads_its_branch(tmp_path):
    _main_repo(tmp_path)
    assert git_revision(tmp_path / "main") == SHA_MAIN


def test_a_linked_worktree_reads_head_there_and_refs_in_the_common_dir(tmp_path):
    git = _main_repo(tmp_path)
    wt_git = git / "worktrees" / "feature"
    wt_git.mkdir(parents=True)
    (wt_git / "HEAD").write_text("ref: refs/heads/feature\n")
    (wt_git / "commondir").write_text("../..\n")
    wt = tmp_path / "wt" / "feature"
    wt.mkdir(parents=True)
    (wt / ".git").write_text(f"gitdir: {wt_git}\n")
    assert git_revision(wt) == SHA_BRANCH  # from the main repository's packed-refs


def test_no_repository_is_unknown(tmp_path):
    assert git_revision(tmp_path) == "unknown"
