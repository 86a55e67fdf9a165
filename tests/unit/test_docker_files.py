"""docker/ stays consistent with the CLI (Docker itself does not run here)."""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
from functools import lru_cache
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
DOCKER = ROOT / "docker"


@pytest.fixture(scope="module")
def compose():
    return yaml.safe_load((DOCKER / "compose.yaml").read_text())


@lru_cache(maxsize=None)
def cli_help(cmd: str) -> str:
    env = {**os.environ, "COLUMNS": "250", "TERM": "dumb", "NO_COLOR": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "server.cli", cmd, "--help"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, f"`dmp-coach {cmd} --help` failed: {proc.stderr[-500:]}"
    return proc.stdout


def python_services(compose):
    return {name: svc for name, svc in compose["services"].items() if svc.get("image", "").startswith("dmp-coach")}


def test_expected_containers(compose):
    services = compose["services"]
    assert services["zenohd"]["image"].startswith("eclipse/zenohd")
    commands = {name: svc["command"][0] for name, svc in python_services(compose).items()}
    assert sorted(commands.values()) == ["api", "service", "sim", "sim"]
    robots = sorted(
        svc["command"][svc["command"].index("--robot") + 1]
        for svc in python_services(compose).values()
        if svc["command"][0] == "sim"
    )
    assert robots == ["planar3", "talos_left_arm"]


def test_every_command_uses_real_subcommands_and_flags(compose):
    for name, svc in python_services(compose).items():
        cmd = svc["command"]
        assert isinstance(cmd, list) and cmd, name
        text = cli_help(cmd[0])
        flags = [a for a in cmd[1:] if a.startswith("--")]
        assert flags, name
        for flag in flags:
            assert re.search(rf"(?<![\w-]){re.escape(flag)}(?![\w-])", text), (
                f"{name}: `dmp-coach {cmd[0]}` has no flag {flag}"
            )


def test_endpoints_ports_and_credentials_agree(compose):
    import zenoh

    cfg = zenoh.Config.from_file(str(DOCKER / "zenoh" / "zenohd.json5"))
    listen = json.loads(cfg.get_json("listen/endpoints"))
    assert listen == ["tcp/0.0.0.0:7447"]
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    usrpwd = json.loads(cfg.get_json("transport/auth/usrpwd"))
    router = compose["services"]["zenohd"]
    mounts = {v.split(":")[1]: v.split(":")[0] for v in router["volumes"]}
    assert usrpwd["dictionary_file"] in mounts
    assert "-c" in router["command"] and router["command"][router["command"].index("-c") + 1] in mounts
    creds = (DOCKER / mounts[usrpwd["dictionary_file"]].lstrip("./")).read_text().split()
    for name, svc in python_services(compose).items():
        cmd = svc["command"]
        assert cmd[cmd.index("--connect") + 1] == "tcp/zenohd:7447", name
        env = svc["environment"]
        user = re.sub(r"\$\{\w+:-(.*)\}", r"\1", env["DMP_COACH_ZENOH_USER"])
        password = re.sub(r"\$\{\w+:-(.*)\}", r"\1", env["DMP_COACH_ZENOH_PASSWORD"])
        assert f"{user}:{password}" in creds, name
    # The settings module reads these variables.
    from server.settings import Settings

    assert {"zenoh_user", "zenoh_password"} <= set(Settings.model_fields)


def test_host_ports_are_loopback_only(compose):
    published = []
    for name, svc in compose["services"].items():
        for port in svc.get("ports", []):
            published.append(port)
            assert str(port).startswith("127.0.0.1:"), f"{name} publishes {port} beyond loopback"
    assert "127.0.0.1:8000:8000" in published
    api = compose["services"]["api"]["command"]
    assert api[api.index("--port") + 1] == "8000" and api[api.index("--host") + 1] == "0.0.0.0"
    service = compose["services"]["service"]["command"]
    assert service[service.index("--meshcat-port") + 1] == "7000"
    assert any(p.startswith("127.0.0.1:7000") for p in compose["services"]["service"]["ports"])


def test_data_volume(compose):
    svc = compose["services"]["service"]
    data_dir = svc["command"][svc["command"].index("--data-dir") + 1]
    assert any(v.endswith(":" + data_dir) for v in svc["volumes"])
    assert set(compose["volumes"]) >= {v.split(":")[0] for v in svc["volumes"]}


def test_dockerfile():
    text = (DOCKER / "Dockerfile").read_text()
    assert re.search(r"^FROM python:3\.11-slim\b", text, re.M)
    assert "-c requirements.lock" in text
    assert re.search(r'^ENTRYPOINT \["dmp-coach"\]', text, re.M)
    for line in re.findall(r"^COPY (?!--from)(.+)$", text, re.M):
        for src in line.split()[:-1]:  # the last token is the destination
            assert "*" in src or (ROOT / src.rstrip("/")).exists(), f"COPY {src}: no such path"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_router_config_really_requires_the_credentials(tmp_path):
    """The zenohd config, loaded by zenoh itself (loopback port, local credentials file)."""
    import zenoh

    from server.wire.fabric import client_config

    creds = tmp_path / "credentials.txt"
    creds.write_text((DOCKER / "zenoh" / "credentials.txt").read_text())
    user, password = creds.read_text().split()[0].split(":", 1)
    cfg = zenoh.Config.from_file(str(DOCKER / "zenoh" / "zenohd.json5"))
    ep = f"tcp/127.0.0.1:{_free_port()}"
    cfg.insert_json5("listen/endpoints", json.dumps([ep]))
    cfg.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(creds)))
    router = zenoh.open(cfg)
    try:
        ok = zenoh.open(client_config(ep, user=user, password=password))
        try:
            assert ok.info.routers_zid()
        finally:
            ok.close()
        bad = client_config(ep, user=user, password=password + "-wrong")
        bad.insert_json5("connect/timeout_ms", "1000")
        with pytest.raises(Exception):
            s = zenoh.open(bad)
            try:
                assert s.info.routers_zid(), "no router"
            finally:
                s.close()
    finally:
        router.close()


def test_router_config_has_the_access_control_list_of_up():
    """zenohd.json5 holds the very ACL ``dmp-coach up`` generates (identities = user names), and
    credentials.txt one user per identity."""
    import zenoh

    from server.wire.acl import access_control
    from server.wire.credentials import IDENTITIES

    cfg = zenoh.Config.from_file(str(DOCKER / "zenoh" / "zenohd.json5"))
    generated = zenoh.Config()  # through zenoh as well: it fills in the fields left out
    generated.insert_json5("access_control", json.dumps(access_control({i: i for i in IDENTITIES})))
    assert json.loads(cfg.get_json("access_control")) == json.loads(generated.get_json("access_control"))
    users = [line.split(":", 1)[0] for line in (DOCKER / "zenoh" / "credentials.txt").read_text().split()]
    assert sorted(users) == sorted(IDENTITIES)


def test_each_container_has_its_own_identity(compose):
    identity = {name: svc["environment"]["DMP_COACH_ZENOH_USER"] for name, svc in python_services(compose).items()}
    assert identity == {"service": "service", "sim-planar3": "robot", "sim-talos": "robot", "api": "api"}
