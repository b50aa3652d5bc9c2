"""Shared readers for the deployment tests: pyproject scripts, Dockerfiles, .dockerignore, compose,
systemd unit files, and the project's CLIs.

The deployment files name programs, paths and options that live elsewhere in the repository; these
helpers read both sides so each test can cross-check one against the other. Nothing here needs a
Docker engine or a running systemd.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
import tomllib
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
DOCKER = REPO / "docker"
DEPLOY = REPO / "deploy"
SYSTEMD = DEPLOY / "systemd"
# The venv the suite runs in: its bin/ holds the console scripts of the editable installs.
VENV_BIN = Path(sys.executable).parent
DISTRIBUTIONS = ("protocol", "device_sim", "service", "client")


# ------------------------------------------------------------------ pyproject.toml
@dataclass(frozen=True)
class Distribution:
    name: str  # as in [project] name, e.g. "solenoid-service"
    version: str
    path: Path  # the folder holding pyproject.toml
    scripts: dict[str, str]  # [project.scripts]
    dependencies: tuple[str, ...]

    @property
    def wheel_prefix(self) -> str:
        """The name a wheel file starts with (PEP 427: runs of -_. become _)."""
        return re.sub(r"[-_.]+", "_", self.name)


@cache
def distributions() -> dict[str, Distribution]:
    out = {}
    for folder in DISTRIBUTIONS:
        project = tomllib.loads((REPO / folder / "pyproject.toml").read_text())["project"]
        out[project["name"]] = Distribution(
            project["name"],
            project["version"],
            REPO / folder,
            dict(project.get("scripts", {})),
            tuple(project.get("dependencies", ())),
        )
    return out


def console_scripts() -> dict[str, Distribution]:
    """Every console script the project declares, with the distribution declaring it."""
    return {script: dist for dist in distributions().values() for script in dist.scripts}


def distribution_for_wheel(wheel_glob: str) -> Distribution:
    stem = Path(wheel_glob).name.split("-")[0]
    for dist in distributions().values():
        if dist.wheel_prefix == stem:
            return dist
    raise AssertionError(f"{wheel_glob}: no local distribution builds a wheel named {stem}-*")


# ------------------------------------------------------------------ the CLIs
def cli_path(script: str) -> Path:
    """The console script in the test venv, or a clear failure (never a skip) if it is missing."""
    if script not in console_scripts():
        pytest.fail(f"{script!r} is not a console script of any pyproject.toml (declared: {sorted(console_scripts())})")
    path = VENV_BIN / script
    if not path.exists():
        dist = console_scripts()[script]
        pytest.fail(
            f"{script} is declared by {dist.name} but not installed in {VENV_BIN}: "
            f"the CLI does not exist yet, or the venv is stale (make venv)"
        )
    return path


@cache
def cli_help(script: str) -> str:
    proc = subprocess.run([str(cli_path(script)), "--help"], capture_output=True, text=True, timeout=60, cwd=REPO)
    if proc.returncode != 0:
        pytest.fail(f"`{script} --help` exited {proc.returncode}:\n{proc.stderr[-3000:]}")
    return proc.stdout


def long_options(argv: list[str]) -> list[str]:
    return [a.split("=", 1)[0] for a in argv if a.startswith("--") and len(a) > 2]


def assert_cli_accepts(argv: list[str], where: str) -> None:
    """``argv[0]`` is a project console script whose ``--help`` lists every long option used."""
    script = Path(argv[0]).name
    assert script in console_scripts(), (
        f"{where}: runs {argv[0]!r}, which is none of the project's console scripts {sorted(console_scripts())}"
    )
    help_text = cli_help(script)
    missing = [
        opt for opt in long_options(argv[1:]) if not re.search(rf"(?<![\w-]){re.escape(opt)}(?![\w-])", help_text)
    ]
    assert not missing, f"{where}: `{script} --help` does not list {missing}:\n{help_text}"


# ------------------------------------------------------------------ Dockerfiles
@dataclass
class Instruction:
    keyword: str
    args: str
    line: int

    def flags_and_rest(self) -> tuple[dict[str, str], str]:
        """Leading ``--flag=value`` options (COPY --from=..., RUN --mount=...) and the rest."""
        flags, rest = {}, self.args
        while m := re.match(r"--([\w-]+)(?:=(\S*))?\s+", rest):
            flags[m.group(1)] = m.group(2) or ""
            rest = rest[m.end() :]
        return flags, rest

    def exec_form(self) -> list[str]:
        text = self.args.strip()
        if text.startswith("["):
            return json.loads(text)
        return ["/bin/sh", "-c", text]


@dataclass
class Stage:
    base: str
    name: str | None
    instructions: list[Instruction] = field(default_factory=list)

    def all(self, keyword: str) -> list[Instruction]:
        return [i for i in self.instructions if i.keyword == keyword]

    def last(self, keyword: str) -> Instruction | None:
        found = self.all(keyword)
        return found[-1] if found else None


def dockerfiles() -> list[Path]:
    return sorted(
        p
        for p in DOCKER.rglob("*")
        if p.is_file()
        and not p.name.endswith(".dockerignore")
        and (p.name == "Dockerfile" or p.name.startswith("Dockerfile.") or p.name.endswith(".Dockerfile"))
    )


def parse_dockerfile(path: Path) -> tuple[dict[str, str], list[Stage]]:
    """(global ARG defaults, stages). Enough of the Dockerfile grammar for these files."""
    logical: list[tuple[int, str]] = []
    buf, start = "", 0
    for n, raw in enumerate(path.read_text().splitlines(), 1):
        stripped = raw.strip()
        if stripped.startswith("#") or (not stripped and not buf):
            continue
        if not buf:
            start = n
        if stripped.endswith("\\"):
            buf += stripped[:-1] + " "
            continue
        logical.append((start, buf + stripped))
        buf = ""
    global_args: dict[str, str] = {}
    stages: list[Stage] = []
    for line, text in logical:
        keyword, _, args = text.partition(" ")
        keyword, args = keyword.upper(), args.strip()
        if keyword == "FROM":
            m = re.fullmatch(r"(?:--\S+\s+)*(\S+)(?:\s+AS\s+(\S+))?", args, re.IGNORECASE)
            assert m, f"{path}:{line}: cannot read FROM {args!r}"
            base = re.sub(r"\$\{?(\w+)\}?", lambda v: global_args.get(v.group(1), v.group(0)), m.group(1))
            stages.append(Stage(base, m.group(2)))
        elif not stages and keyword == "ARG":
            name, _, default = args.partition("=")
            global_args[name] = default
        else:
            assert stages, f"{path}:{line}: {keyword} before the first FROM"
            stages[-1].instructions.append(Instruction(keyword, args, line))
    return global_args, stages


# ------------------------------------------------------------------ .dockerignore
def _ignore_regex(pattern: str) -> re.Pattern[str]:
    """A .dockerignore pattern (Go filepath.Match plus ``**``) as a regex on a relative path."""
    out, i = "", 0
    while i < len(pattern):
        c = pattern[i]
        if pattern.startswith("**", i):
            out += ".*"
            i += 2
            if pattern.startswith("/", i):
                out, i = out[:-2] + "(?:.*/)?", i + 1
            continue
        out += {"*": "[^/]*", "?": "[^/]"}.get(c, re.escape(c))
        i += 1
    return re.compile(out)


@dataclass(frozen=True)
class DockerIgnore:
    rules: tuple[tuple[bool, re.Pattern[str]], ...]  # (is_exception, regex)

    @classmethod
    def read(cls, path: Path) -> DockerIgnore:
        rules = []
        for raw in path.read_text().splitlines():
            line = raw.strip()
            if not line or line.startswith("#"):
                continue
            negate = line.startswith("!")
            pattern = os.path.normpath(line.lstrip("!").strip()).lstrip("/")
            rules.append((negate, _ignore_regex(pattern)))
        return cls(tuple(rules))

    def excluded(self, rel: str) -> bool:
        """Docker's rule: the last pattern matching the path, or one of its parents, decides."""
        parts = rel.split("/")
        candidates = ["/".join(parts[:k]) for k in range(1, len(parts) + 1)]
        verdict = False
        for negate, regex in self.rules:
            if any(regex.fullmatch(c) for c in candidates):
                verdict = not negate
        return verdict

    def context_files(self, root: Path, under: Path | None = None) -> list[str]:
        base = under or root
        files = [base] if base.is_file() else sorted(p for p in base.rglob("*") if p.is_file())
        rels = (p.relative_to(root).as_posix() for p in files)
        return [r for r in rels if not self.excluded(r)]


def dockerignore_for(dockerfile: Path) -> DockerIgnore:
    """BuildKit prefers <Dockerfile>.dockerignore beside the Dockerfile to the context's own."""
    for candidate in (dockerfile.with_name(dockerfile.name + ".dockerignore"), REPO / ".dockerignore"):
        if candidate.exists():
            return DockerIgnore.read(candidate)
    return DockerIgnore(())


# ------------------------------------------------------------------ compose
_VAR = re.compile(r"\$\{(\w+)(?::?-([^}]*))?\}")


def interpolate(value: str) -> str:
    """Compose ``${VAR}``/``${VAR:-default}`` as they resolve with none of the variables set."""
    return _VAR.sub(lambda m: m.group(2) or "", value)


@cache
def compose() -> dict:
    import yaml

    return yaml.safe_load((DOCKER / "compose.yaml").read_text())


def argv_of(value: str | list[str] | None) -> list[str]:
    if value is None:
        return []
    if isinstance(value, str):
        return shlex.split(interpolate(value))
    return [interpolate(str(v)) for v in value]


def compose_stage(name: str) -> Stage:
    """The Dockerfile stage a compose service builds."""
    build = compose()["services"][name]["build"]
    dockerfile = (DOCKER / build["context"] / build["dockerfile"]).resolve()
    assert dockerfile.is_file(), f"{name}: no Dockerfile at {dockerfile}"
    stages = {s.name: s for s in parse_dockerfile(dockerfile)[1]}
    assert build.get("target") in stages, f"{name}: target {build.get('target')!r} not in {dockerfile}"
    return stages[build["target"]]


def effective_argv(name: str) -> list[str]:
    """What the container executes: compose entrypoint/command over the image's ENTRYPOINT/CMD."""
    svc = compose()["services"][name]
    stage = compose_stage(name)
    entry = argv_of(svc["entrypoint"]) if "entrypoint" in svc else stage.last("ENTRYPOINT").exec_form()
    if "command" in svc:
        cmd = argv_of(svc["command"])
    elif "entrypoint" in svc:
        cmd = []  # a new entrypoint drops the image's CMD
    else:
        cmd = stage.last("CMD").exec_form() if stage.last("CMD") else []
    return entry + cmd


# ------------------------------------------------------------------ images' health probes
ROUTER_CONFIG = DOCKER / "zenoh-router.json5"
CAN_GROUP = "239.74.163.2"  # python-can's udp_multicast IPv4 default group


@cache
def docker_stages() -> dict[str, Stage]:
    return {s.name: s for s in parse_dockerfile(DOCKER / "Dockerfile")[1]}


def stage_env(stage) -> dict[str, str]:
    """ENV of a stage and of the stages it is built FROM."""
    env = stage_env(docker_stages()[stage.base]) if stage.base in docker_stages() else {}
    for instr in stage.all("ENV"):
        env.update(dict(pair.split("=", 1) for pair in shlex.split(instr.args)))
    return env


def healthcheck(stage_name: str) -> tuple[list[str], dict[str, str], float]:
    """(argv, env, Docker's --timeout in s) of a stage's HEALTHCHECK, mapped onto this checkout."""
    stage = docker_stages()[stage_name]
    options, _, cmd = stage.last("HEALTHCHECK").args.partition("CMD ")
    argv = json.loads(cmd)
    copies = {
        i.args.split()[-1]: REPO / i.args.split()[0]
        for s in docker_stages().values()
        for i in s.all("COPY")
        if "--from" not in i.args
    }
    assert argv[0] == "python" and argv[1] in copies, argv
    timeout = re.search(r"--timeout=(\d+)s", options)
    env = {**os.environ, **{k: v for k, v in stage_env(stage).items() if k != "PATH"}}
    return [sys.executable, str(copies[argv[1]])] + argv[2:], env, float(timeout.group(1))


def with_timeout(argv: list[str], timeout_s: float) -> list[str]:
    i = argv.index("--timeout-s")
    return argv[: i + 1] + [str(timeout_s)] + argv[i + 2 :]


def toml_table(name: str, table: dict) -> str:
    # JSON scalars and lists of strings are valid TOML values.
    return f"[{name}]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in table.items())


def docker_config_on_udp_multicast(tmp_path: Path) -> Path:
    """docker/service.toml with its CAN bus swapped for udp_multicast: this kernel may lack vcan."""
    docker_cfg = tomllib.loads((DOCKER / "service.toml").read_text())
    config = tmp_path / "service.toml"
    config.write_text(
        toml_table("service", docker_cfg["service"])
        + "[[can]]\n"
        + f'interface = "udp_multicast"\nchannel = "{CAN_GROUP}"\nfd = true\n'
        + toml_table("zenoh", docker_cfg["zenoh"])
    )
    return config


# ------------------------------------------------------------------ systemd unit files
def read_unit(path: Path) -> dict[str, list[tuple[str, str]]]:
    """Sections of a systemd-style INI file as ordered (key, value) lists: keys may repeat."""
    sections: dict[str, list[tuple[str, str]]] = {}
    current = None
    for n, raw in enumerate(path.read_text().splitlines(), 1):
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], [])
            continue
        assert current is not None, f"{path}:{n}: key outside a section"
        key, sep, value = line.partition("=")
        assert sep, f"{path}:{n}: not KEY=VALUE: {line!r}"
        current.append((key.strip(), value.strip()))
    return sections


def unit_values(unit: dict, section: str, key: str) -> list[str]:
    return [v for k, v in unit.get(section, []) if k == key]


def unit_value(unit: dict, section: str, key: str) -> str:
    values = unit_values(unit, section, key)
    assert len(values) == 1, f"[{section}] {key}: expected one value, found {values}"
    return values[0]


def exec_argv(value: str) -> list[str]:
    """An Exec*= line without systemd's prefix characters (-, @, +, !, :)."""
    return shlex.split(value.lstrip("-@+!:"))
