"""The deployment READMEs name real files, and every shipped deployment file is documented."""

from __future__ import annotations

import re

import pytest
from deploytools import DEPLOY, DOCKER, REPO

READMES = [DOCKER / "README.md", DEPLOY / "README.md"]
# Files the instructions themselves tell the reader to create.
CREATED = {"docker/service.can0.toml"}
PATH = re.compile(r"(?<![\w/.@-])((?:docker|deploy|protocol|device_sim|service|tests|tools)/[\w./-]*\w)")


@pytest.mark.parametrize("readme", READMES, ids=[p.relative_to(REPO).as_posix() for p in READMES])
def test_paths_named_in_readme_exist(readme):
    missing = sorted(
        {p for p in PATH.findall(readme.read_text()) if "*" not in p and p not in CREATED and not (REPO / p).exists()}
    )
    assert not missing, f"{readme.relative_to(REPO)} names {missing}"


@pytest.mark.parametrize("folder", [DOCKER, DEPLOY], ids=["docker", "deploy"])
def test_every_shipped_file_is_documented(folder):
    text = (folder / "README.md").read_text()
    undocumented = [
        p.relative_to(folder).as_posix()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name != "README.md" and p.relative_to(folder).as_posix() not in text
    ]
    assert not undocumented, f"{folder.name}/README.md does not mention {undocumented}"
