"""The container files without Docker: docker-compose.yml against the Compose
specification, every command line in it (and in ``dve demo``) a real ``dve`` command with
valid flags, the server's environment valid settings, and the Dockerfile installing the
package with the README's own command, as a non-root user, with ``dve`` as entry point."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import click
import pytest
from ruamel.yaml import YAML

from dve.cli import cli
from dve.client.demo.main import DemoOptions, DemoPorts, plan_children
from dve.server.config import load_settings

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker-compose.yml"
DOCKERFILE = ROOT / "Dockerfile"
SERVICES = {"server", "client", "tracker", "haptic", "recorder"}
_DEFAULTED = re.compile(r"\$\{(\w+):-([^}]*)\}")


def compose() -> dict[str, Any]:
    return YAML(typ="safe").load(COMPOSE.read_text())


def services() -> dict[str, dict[str, Any]]:
    return compose()["services"]


def parse_dve(argv: list[str]) -> click.Context:
    """``argv`` (after ``dve``) parsed by the real command: unknown commands or flags raise."""
    name, *args = argv
    command = cli.commands.get(name)
    if command is None:
        raise click.UsageError(f"no dve command {name!r}")
    return command.make_context(f"dve {name}", list(args))


def interpolated(value: Any) -> str:
    """A compose value with ``${VAR:-default}`` as it is when VAR is unset."""
    return _DEFAULTED.sub(lambda m: m.group(2), str(value))


def dockerfile_instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with continuation lines joined, comments dropped."""
    text = re.sub(r"\\\n", " ", DOCKERFILE.read_text())
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            word, _, rest = line.partition(" ")
            out.append((word.upper(), " ".join(rest.split())))
    return out


def readme_install_command() -> str:
    """The first line of the first shell block of the README's set-up section."""
    readme = (ROOT / "README.md").read_text()
    section = readme.split("## Set-up on a fresh machine", 1)[1].split("\n## ", 1)[0]
    block = section.split("```sh\n", 1)[1].split("```", 1)[0]
    return block.splitlines()[0].strip()


def test_compose_file_validates_against_the_compose_specification() -> None:
    checker = Path(sys.executable).parent / "check-jsonschema"
    result = subprocess.run([str(checker), "--builtin-schema", "vendor.compose-spec",
                             str(COMPOSE)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr


def test_the_command_check_refuses_what_dve_would_refuse() -> None:
    with pytest.raises(click.UsageError):
        parse_dve(["client", "--no-such-flag"])
    with pytest.raises(click.UsageError):
        parse_dve(["serve"])
    with pytest.raises(click.BadParameter):
        parse_dve(["client", "--control-port", "not-a-port"])


def test_every_service_command_and_health_check_is_a_real_dve_command_line() -> None:
    found = services()
    assert set(found) >= SERVICES
    for name, service in found.items():
        parse_dve(service["command"])
        if service["healthcheck"].get("disable"):
            continue
        probe = service["healthcheck"]["test"]
        assert probe[:2] == ["CMD", "dve"], name
        assert probe[2] == "status", name
        parse_dve(probe[2:])


def test_the_server_environment_is_valid_settings_on_the_compose_network() -> None:
    found = services()
    server = found["server"]
    settings = load_settings(None, {k: interpolated(v) for k, v in
                                    server["environment"].items()}, {})
    address = server["networks"]["dve"]["ipv4_address"]
    assert settings.iface == address and settings.ttl == 1
    assert settings.snapshot_dir is not None and not settings.restore
    mounts = [volume.split(":") for volume in server["volumes"]]
    assert any(target == settings.snapshot_dir and source in compose()["volumes"]
               for source, target in mounts)
    status = parse_dve(server["healthcheck"]["test"][2:])
    assert status.params["address"] == f"{address}:{settings.control_port}"
    for name in SERVICES - {"server"}:
        params = parse_dve(found[name]["command"]).params
        if name == "recorder":
            assert params["server"] == f"{address}:{settings.control_port}"
        else:
            assert params["server_host"] == address, name
            assert params["control_port"] == settings.control_port, name
        assert params["interface"] == "0.0.0.0", name
        assert found[name]["depends_on"]["server"]["condition"] == "service_healthy", name


def test_the_recorder_writes_its_sessions_to_a_volume_and_is_not_restarted_over_them() -> None:
    spec = compose()
    recorder = spec["services"]["recorder"]
    output = parse_dve(recorder["command"]).params["output"]
    mounts = dict(volume.split(":")[::-1] for volume in recorder["volumes"])
    assert str(output.parent) in mounts and mounts[str(output.parent)] in spec["volumes"]
    assert recorder["restart"] == "no"


def test_the_loadtest_profile_runs_a_bounded_self_contained_load_test() -> None:
    spec = compose()
    loadtest = spec["services"]["loadtest"]
    assert loadtest["profiles"] == ["loadtest"] and loadtest["restart"] == "no"
    params = parse_dve(loadtest["command"]).params
    assert params["spawn_server"] and params["server"] is None and params["duration"] > 0
    mounts = dict(volume.split(":")[::-1] for volume in loadtest["volumes"])
    assert mounts[str(params["out"])] in spec["volumes"]
    # every other service runs without naming a profile
    assert [n for n, s in spec["services"].items() if "profiles" in s] == ["loadtest"]


def test_one_bridge_network_restart_policies_and_only_loopback_ports() -> None:
    spec = compose()
    assert list(spec["networks"]) == ["dve"]
    assert spec["networks"]["dve"]["driver"] == "bridge"
    for name, service in spec["services"].items():
        assert list(service["networks"]) == ["dve"], name
        assert service["restart"] in ("unless-stopped", "on-failure", "always", "no"), name
        for port in service.get("ports", []):
            assert str(port).startswith("127.0.0.1:"), (name, port)
    # the scalable service has neither a fixed name nor a fixed address
    client = spec["services"]["client"]
    assert "container_name" not in client and not isinstance(client["networks"], dict)
    server = spec["services"]["server"]
    metrics = int(interpolated(server["environment"]["DVE_METRICS_PORT"]))
    assert server["ports"] == [f"127.0.0.1:{metrics}:{metrics}"]


def test_the_dockerfile_installs_the_readme_way_as_a_user_with_dve_as_entry_point() -> None:
    steps = dockerfile_instructions()
    assert steps[0][0] == "FROM" and re.fullmatch(r"python:3\.11-slim\S*", steps[0][1])
    runs = [args for word, args in steps if word == "RUN" and "pip install" in args]
    assert runs == [readme_install_command()]
    users = [args for word, args in steps if word == "USER"]
    assert users and users[-1] not in ("root", "0")
    install = steps.index(("RUN", readme_install_command()))
    assert steps.index(("USER", users[-1])) < install  # the user owns the venv
    assert ("ENTRYPOINT", '["dve"]') in steps
    check = next(args for word, args in steps if word == "HEALTHCHECK")
    argv = json.loads(check.split(" CMD ", 1)[1])  # the exec form: a JSON array
    assert argv[:2] == ["dve", "status"]
    parse_dve(argv[1:])


def test_the_demo_starts_real_dve_command_lines(tmp_path: Path) -> None:
    ports = DemoPorts(multicast=40000, control=40001, snapshot=40002, metrics=40003,
                      http=40004)
    server, clients = plan_children(DemoOptions(out=tmp_path, bots=4), ports)
    settings = load_settings(None, {}, {k: v for k, v in parse_dve(server.argv).params.items()
                                        if v is not None and k != "config_file"})
    assert (settings.iface, settings.ttl) == ("127.0.0.1", 0)
    names = [c.name for c in clients]
    assert names == ["bot-1", "bot-2", "bot-3", "bot-4", "tracker", "haptic", "recorder",
                     "viewer"]
    for child in clients:
        params = parse_dve(child.argv).params
        if child.name == "recorder":
            assert params["server"] == "127.0.0.1:40001" and params["output"] == (
                tmp_path / "session.dvr")
        else:
            assert (params["server_host"], params["control_port"]) == ("127.0.0.1", 40001)
        assert (params["session_port"], params["interface"]) == (40000, "127.0.0.1"), child.name
    assert parse_dve(clients[-1].argv).params["http_port"] == 40004
    assert parse_dve(clients[names.index("haptic")].argv).params["tool_path"] == "push"
