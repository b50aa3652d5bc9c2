"""Every relative link and anchor in every Markdown file of the repository resolves.

A link ``[text](path)``, ``[text](path#anchor)`` or ``[text](#anchor)`` must name an existing file
(or folder) relative to the Markdown file, and an anchor must match a heading of the target as
GitHub slugs it: lower case, punctuation other than ``-`` and ``_`` dropped, spaces to ``-``,
repeated headings suffixed ``-1``, ``-2``, ... External links (``scheme:``) are not fetched.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SKIP_DIRS = {".venv", ".git", "build", "dist", "node_modules", ".pytest_cache", "__pycache__", "out"}
FENCE = re.compile(r"^(```|~~~)")
LINK = re.compile(r"(?<!!)\[(?:[^\]\[]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
IMAGE = re.compile(r"!\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")


def markdown_files() -> list[Path]:
    return sorted(
        p
        for p in REPO.rglob("*.md")
        if not any(part in SKIP_DIRS or part.endswith(".egg-info") for part in p.relative_to(REPO).parts)
    )


def prose_lines(text: str):
    """(line number, line) outside fenced code blocks, with inline code spans blanked."""
    fenced = False
    for n, line in enumerate(text.splitlines(), 1):
        if FENCE.match(line.lstrip()):
            fenced = not fenced
            continue
        if not fenced:
            yield n, re.sub(r"`[^`]*`", lambda m: " " * len(m.group(0)), line)


def slug(heading: str) -> str:
    text = re.sub(r"`([^`]*)`", r"\1", heading)  # code spans keep their text
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", text)  # links keep their text
    text = re.sub(r"<[^>]+>", "", text).strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)  # \w: unicode letters, digits, _
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    fenced = False
    for line in path.read_text(encoding="utf-8").splitlines():
        if FENCE.match(line.lstrip()):
            fenced = not fenced
            continue
        m = None if fenced else HEADING.match(line)
        if m:
            base = slug(m.group(2))
            k = seen.get(base, 0)
            seen[base] = k + 1
            out.add(base if k == 0 else f"{base}-{k}")
    out |= set(re.findall(r"<a\s+(?:name|id)=\"([^\"]+)\"", path.read_text(encoding="utf-8")))
    return out


def links(path: Path):
    for n, line in prose_lines(path.read_text(encoding="utf-8")):
        for rx in (LINK, IMAGE):
            for m in rx.finditer(line):
                yield n, m.group(1)


def check(md: Path) -> list[str]:
    bad = []
    for n, target in links(md):
        if re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*:", target):  # http:, https:, mailto:, ...
            continue
        file_part, _, anchor = target.partition("#")
        dest = md if not file_part else (md.parent / file_part).resolve()
        where = f"{md.relative_to(REPO)}:{n}: ({target})"
        if not dest.exists():
            bad.append(f"{where}: no such file {file_part}")
            continue
        if anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            bad.append(f"{where}: no heading #{anchor} in {dest.relative_to(REPO)}")
    return bad


def test_slug_is_githubs():
    assert slug("6. Zenoh payloads") == "6-zenoh-payloads"
    assert slug("Setting up `vcan0` with CAN FD") == "setting-up-vcan0-with-can-fd"
    assert (
        slug("Without vcan: `udp_multicast` in a private network namespace")
        == "without-vcan-udp_multicast-in-a-private-network-namespace"
    )
    assert slug("4.1 The sample stream (SAMPLES)") == "41-the-sample-stream-samples"


def test_checker_sees_a_broken_link(tmp_path, monkeypatch):
    monkeypatch.setattr(sys.modules[__name__], "REPO", tmp_path)
    (tmp_path / "a.md").write_text(
        "# Top\n## Top\n[ok](#top-1) [ok](b.md#x) [bad](#nope) [bad](c.md)\n"
        "```\n[not a link](nowhere.md)\n```\n`[code](nowhere.md)`\n"
    )
    (tmp_path / "b.md").write_text("# X\n")
    bad = check(tmp_path / "a.md")
    assert len(bad) == 2 and "#nope" in bad[0] and "c.md" in bad[1], bad


def test_there_are_markdown_files():
    names = {p.relative_to(REPO).as_posix() for p in markdown_files()}
    assert {"README.md", "protocol/PROTOCOL.md", "DESIGN.md"} <= names, names


@pytest.mark.parametrize("md", markdown_files(), ids=lambda p: p.relative_to(REPO).as_posix())
def test_relative_links_and_anchors_resolve(md):
    bad = check(md)
    assert not bad, "\n".join(bad)
