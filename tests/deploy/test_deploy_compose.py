"""docker/compose.yaml, checked without a Docker engine: the Compose specification's JSON schema,
the images and Dockerfile targets it names, the files it mounts, and the commands it runs."""

from __future__ import annotations

import json
from importlib import metadata
from pathlib import Path

import jsonschema
import pytest
from deploytools import DOCKER, REPO, argv_of, assert_cli_accepts, compose, effective_argv, interpolate

# The specification lives beside the repository (shared reference material), never in it.
COMPOSE_SPEC = REPO.parent / "shared" / "reference" / "compose-spec.json"
ROUTER_IMAGE = "eclipse/zenoh"
SERVICES = sorted(compose()["services"])


def test_compose_file_validates_against_the_compose_specification():
    assert COMPOSE_SPEC.exists(), f"Compose specification schema not found at {COMPOSE_SPEC}"
    schema = json.loads(COMPOSE_SPEC.read_text())
    # Its "$schema" spells draft-07 without the trailing "#", which jsonschema does not map.
    assert "draft-07" in schema["$schema"], schema["$schema"]
    jsonschema.Draft7Validator.check_schema(schema)
    validator = jsonschema.Draft7Validator(schema)
    errors = sorted(validator.iter_errors(compose()), key=lambda e: list(e.path))
    assert not errors, "\n".join(f"{'/'.join(map(str, e.path))}: {e.message}" for e in errors)


def test_runs_router_simulator_service_and_monitor():
    images = {name: svc.get("image", "") for name, svc in compose()["services"].items()}
    assert any(i.startswith(ROUTER_IMAGE + ":") for i in images.values()), images
    programs = {effective_argv(name)[0] for name in SERVICES if "build" in compose()["services"][name]}
    assert {"solenoid-sim", "solenoid-service", "solenoid-monitor"} <= programs, programs


def test_zenoh_router_image_matches_the_python_binding():
    binding = metadata.version("eclipse-zenoh")
    tags = [
        svc["image"].rpartition(":")[2]
        for svc in compose()["services"].values()
        if svc.get("image", "").startswith(ROUTER_IMAGE + ":")
    ]
    assert tags == [binding], f"router image tag(s) {tags}; eclipse-zenoh in the venv is {binding}"


@pytest.mark.parametrize("name", SERVICES)
def test_service_shares_the_hosts_network_namespace(name):
    """SocketCAN interfaces (vcan0, can0) exist only in the host's network namespace."""
    assert compose()["services"][name].get("network_mode") == "host"


@pytest.mark.parametrize("name", SERVICES)
def test_images_are_pinned(name):
    image = compose()["services"][name].get("image")
    assert image, f"{name}: no image name (a built image would get a generated one)"
    assert ":" in image and not image.endswith(":latest"), f"{name}: pin {image} by tag"


BUILT = [n for n in SERVICES if "build" in compose()["services"][n]]


def test_build_context_is_the_repository_root():
    for name in BUILT:
        assert (DOCKER / compose()["services"][name]["build"]["context"]).resolve() == REPO


@pytest.mark.slow
@pytest.mark.parametrize("name", BUILT)
def test_command_is_a_project_console_script_the_cli_accepts(name):
    assert_cli_accepts(effective_argv(name), f"compose service {name}")


@pytest.mark.parametrize("name", SERVICES)
def test_bind_mounted_files_exist(name):
    for volume in compose()["services"][name].get("volumes", []):
        source = interpolate(volume if isinstance(volume, str) else volume["source"]).split(":")[0]
        if source.startswith((".", "/")):
            assert (DOCKER / source).exists(), f"{name}: mounts {source}, which does not exist"


def test_same_image_name_means_same_build():
    """The monitor reuses the service image: both entries must build it identically."""
    by_image: dict[str, list[dict]] = {}
    for svc in compose()["services"].values():
        if "build" in svc:
            by_image.setdefault(svc["image"], []).append(svc["build"])
    for image, builds in by_image.items():
        assert all(b == builds[0] for b in builds), f"{image}: built differently: {builds}"


def test_router_config_mounted_is_the_one_in_docker():
    router = next(s for s in compose()["services"].values() if s.get("image", "").startswith(ROUTER_IMAGE + ":"))
    argv = argv_of(router.get("command"))
    config_in_container = argv[argv.index("--config") + 1]
    mounts = {v.split(":")[1]: v.split(":")[0] for v in router["volumes"]}
    assert Path(DOCKER / mounts[config_in_container]).resolve() == DOCKER / "zenoh-router.json5"
