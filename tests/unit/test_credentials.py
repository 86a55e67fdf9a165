"""Credentials in the data dir, the access control list, TLS with mutual authentication, and
waiting for the router: with real zenoh routers and sessions on loopback (in this process)."""

from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
import threading
import time

import pytest
import zenoh

from server.wire import keys
from server.wire.acl import RULES, access_control
from server.wire.credentials import (
    IDENTITIES,
    CredentialsError,
    credential_for,
    ensure_credentials,
    load_credentials,
    write_client_config,
)
from server.wire.fabric import FabricAuthError, Tls, open_router, open_session, open_stack_router
from tests.support.stack import free_port, wait_until


def mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_created_once_readable_by_the_owner_only(tmp_path):
    data = tmp_path / "data"
    creds = ensure_credentials(data)
    assert set(creds.users) == set(IDENTITIES)
    passwords = [c.password for c in creds.users.values()]
    assert len(set(passwords)) == len(passwords) and all(len(p) >= 32 for p in passwords)
    assert mode(data) == 0o700 and mode(creds.fabric_dir) == 0o700
    assert mode(creds.fabric_dir / "credentials.json") == 0o600 and mode(creds.dictionary_file) == 0o600
    lines = creds.dictionary_file.read_text().split()
    assert sorted(lines) == sorted(f"{c.user}:{c.password}" for c in creds.users.values())
    again = ensure_credentials(data)  # the second start reads them
    assert again.users == creds.users
    assert load_credentials(tmp_path / "elsewhere") is None


def test_client_config_is_the_observers(tmp_path):
    creds = ensure_credentials(tmp_path)
    path = write_client_config(creds, ["tcp/127.0.0.1:7447"])
    assert path == tmp_path / "fabric-client.json5" and mode(path) == 0o600
    cfg = zenoh.Config.from_file(str(path))
    usrpwd = json.loads(cfg.get_json("transport/auth/usrpwd"))
    assert (usrpwd["user"], usrpwd["password"]) == (creds.of("observer").user, creds.of("observer").password)
    assert json.loads(cfg.get_json("mode")) == "client"
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False


def test_which_credentials_a_command_uses(tmp_path):
    creds = ensure_credentials(tmp_path)
    assert credential_for("robot", data_dir=tmp_path).password == creds.of("robot").password
    assert credential_for("robot", data_dir=tmp_path / "none") is None
    explicit = credential_for("robot", user="u", password="p", data_dir=tmp_path)
    assert (explicit.user, explicit.password) == ("u", "p")
    pw = tmp_path / "pw"
    pw.write_text("secret\n")
    assert credential_for("api", user="u", password_file=pw).password == "secret"
    with pytest.raises(CredentialsError, match="go together"):
        credential_for("api", user="u")
    with pytest.raises(CredentialsError, match="cannot read"):
        credential_for("api", user="u", password_file=tmp_path / "missing")
    (tmp_path / "fabric" / "credentials.json").write_text("{not json")
    with pytest.raises(CredentialsError, match="not a dmp-coach credentials file"):
        credential_for("api", data_dir=tmp_path)


def test_every_identity_has_a_policy_and_only_the_service_commands():
    acl = access_control({i: f"user-{i}" for i in IDENTITIES})
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert {s["id"]: s["usernames"] for s in acl["subjects"]} == {i: [f"user-{i}"] for i in IDENTITIES}
    for identity, rules in RULES.items():
        if identity == "service":
            continue
        for rule in rules:
            if "ingress" in rule["flows"] and "put" in rule["messages"]:
                assert not any(k.endswith("/command") for k in rule["key_exprs"]), (identity, rule)
            if "ingress" in rule["flows"] and {"declare_queryable", "reply"} & set(rule["messages"]):
                assert rule["key_exprs"] == ["coach/robot/*/info"], (identity, rule)


@pytest.fixture
def router(tmp_path):
    creds = ensure_credentials(tmp_path)
    ep = f"tcp/127.0.0.1:{free_port()}"
    r = open_stack_router(ep, creds)
    sessions = []

    def connect(identity):
        c = creds.of(identity)
        s = open_session(ep, user=c.user, password=c.password)
        sessions.append(s)
        return s

    yield ep, creds, connect
    for s in sessions:
        s.close()
    r.close()


def test_the_router_enforces_the_list(router):
    ep, creds, connect = router
    service, robot, observer = connect("service"), connect("robot"), connect("observer")
    got = {"command": [], "state": [], "queries": []}
    service.declare_subscriber(keys.robot_state("a"), lambda s: got["state"].append(s.payload.to_bytes()))
    robot.declare_subscriber(keys.robot_command("a"), lambda s: got["command"].append(s.payload.to_bytes()))
    observer.declare_queryable(keys.service_rpc("main"), lambda q: got["queries"].append(1))
    service.declare_queryable(keys.robot_session("a"), lambda q: q.reply(keys.robot_session("a"), b"{}"))
    wait_until(lambda: (robot.put(keys.robot_state("a"), b"s"), got["state"])[1], 10, message="a state")
    observer.put(keys.robot_command("a"), b"from the observer")
    connect("robot").put(keys.robot_command("a"), b"from another robot")
    service.put(keys.robot_command("a"), b"from the service")
    wait_until(lambda: got["command"], 10, message="the service's command")
    assert got["command"] == [b"from the service"]
    assert list(service.get(keys.service_rpc("main"), payload=b"{}", timeout=1.0)) == []
    assert got["queries"] == []  # the observer's queryable was refused
    assert list(observer.get(keys.robot_session("a"), timeout=1.0)) == []  # the observer may not query
    with pytest.raises(FabricAuthError, match="refused user 'robot'"):
        open_session(ep, user="robot", password="wrong")
    with pytest.raises(FabricAuthError, match="without credentials"):
        open_session(ep)


def test_a_client_waits_for_its_router(tmp_path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    out: list = []
    t = threading.Thread(target=lambda: out.append(open_session(ep, wait=True)), daemon=True)
    t.start()
    time.sleep(0.3)  # the client is waiting now (nothing listens); starting the router late is the point
    assert not out
    r = open_router(ep)
    try:
        t.join(30)
        assert out and out[0] is not None and out[0].info.routers_zid()
        out[0].close()
    finally:
        r.close()
    stop = threading.Event()
    stop.set()
    assert open_session(f"tcp/127.0.0.1:{free_port()}", wait=True, stop=stop) is None


# -- TLS with mutual authentication -------------------------------------------------------------

OPENSSL = shutil.which("openssl")


def _openssl(*args, cwd):
    subprocess.run([OPENSSL, *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def make_ca(d, name):
    _openssl(
        "req",
        "-x509",
        "-newkey",
        "ec",
        "-pkeyopt",
        "ec_paramgen_curve:P-256",
        "-nodes",
        "-days",
        "2",
        "-subj",
        f"/CN={name}",
        "-keyout",
        f"{name}.key",
        "-out",
        f"{name}.pem",
        "-addext",
        "basicConstraints=critical,CA:TRUE",
        "-addext",
        "keyUsage=critical,keyCertSign,cRLSign",
        cwd=d,
    )


def make_cert(d, ca, name):
    """A host certificate signed by ``ca`` (for localhost / 127.0.0.1, server and client use)."""
    ext = d / f"{name}.ext"
    ext.write_text(
        "basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\n"
        "extendedKeyUsage=serverAuth,clientAuth\nsubjectAltName=DNS:localhost,IP:127.0.0.1\n"
    )
    _openssl(
        "req",
        "-newkey",
        "ec",
        "-pkeyopt",
        "ec_paramgen_curve:P-256",
        "-nodes",
        "-subj",
        f"/CN={name}",
        "-keyout",
        f"{name}.key",
        "-out",
        f"{name}.csr",
        cwd=d,
    )
    _openssl(
        "x509",
        "-req",
        "-in",
        f"{name}.csr",
        "-CA",
        f"{ca}.pem",
        "-CAkey",
        f"{ca}.key",
        "-CAcreateserial",
        "-days",
        "2",
        "-extfile",
        ext.name,
        "-out",
        f"{name}.pem",
        cwd=d,
    )
    return Tls(str(d / f"{ca}.pem"), str(d / f"{name}.pem"), str(d / f"{name}.key"))


@pytest.mark.skipif(OPENSSL is None, reason="openssl is needed to make the certificates")
def test_tls_with_mutual_authentication(tmp_path):
    """Two hosts signed by one CA talk over tls/ with usrpwd on top; a client whose certificate
    another CA signed is refused, and so is a right certificate with a wrong password."""
    make_ca(tmp_path, "ca")
    make_ca(tmp_path, "rogue-ca")
    router_tls = make_cert(tmp_path, "ca", "router-host")
    robot_tls = make_cert(tmp_path, "ca", "robot-host")
    rogue_tls = make_cert(tmp_path, "rogue-ca", "rogue-host")
    rogue_tls = Tls(router_tls.root_ca, rogue_tls.certificate, rogue_tls.private_key)  # trusts the router
    creds = ensure_credentials(tmp_path / "data")
    ep = f"tls/localhost:{free_port()}"
    r = open_stack_router(ep, creds, tls=router_tls)
    robot = creds.of("robot")
    try:
        s = open_session(ep, user=robot.user, password=robot.password, tls=robot_tls)
        try:
            assert s.info.routers_zid()
        finally:
            s.close()
        with pytest.raises(FabricAuthError, match="certificate"):
            open_session(ep, user=robot.user, password=robot.password, tls=rogue_tls)
        with pytest.raises(FabricAuthError):
            open_session(ep, user=robot.user, password="wrong", tls=robot_tls)
        with pytest.raises(Exception):  # plain TCP to a TLS endpoint
            open_session(ep.replace("tls/", "tcp/"), user=robot.user, password=robot.password)
    finally:
        r.close()


def test_a_fleets_routers_link_over_tls_with_mutual_authentication(tmp_path):
    """docs/fleet.md's two-host layout: two ``--open`` routers, B linked to A over ``tls/``
    (both with a certificate of the fleet's CA): a state put on B reaches a subscriber on A. A
    router whose certificate another CA signed gets no link: nothing it puts arrives."""
    make_ca(tmp_path, "ca")
    make_ca(tmp_path, "rogue-ca")
    tls_a, tls_b = make_cert(tmp_path, "ca", "lab1"), make_cert(tmp_path, "ca", "lab2")
    rogue = make_cert(tmp_path, "rogue-ca", "rogue")
    rogue = Tls(tls_a.root_ca, rogue.certificate, rogue.private_key)  # trusts A, is not trusted
    link_a, local_a, local_b, local_r = (f"127.0.0.1:{free_port()}" for _ in range(4))
    a = open_router([f"tls/localhost:{link_a.split(':')[1]}", f"tcp/{local_a}"], tls=tls_a, lease_ms=1000)
    b = open_router(f"tcp/{local_b}", connect=f"tls/localhost:{link_a.split(':')[1]}", tls=tls_b, lease_ms=1000)
    r = open_router(f"tcp/{local_r}", connect=f"tls/localhost:{link_a.split(':')[1]}", tls=rogue)
    try:
        on_a, on_b, on_r = (open_session(f"tcp/{ep}") for ep in (local_a, local_b, local_r))
        got: dict[str, threading.Event] = {"b": threading.Event(), "rogue": threading.Event()}
        on_a.declare_subscriber(keys.ALL_STATES, lambda s: got[str(s.key_expr).split("/")[2]].set())
        for _ in range(100):  # until the link and the subscription are known on B (bounded)
            on_b.put(keys.robot_state("b"), b"{}")
            on_r.put(keys.robot_state("rogue"), b"{}")
            if got["b"].wait(0.1):
                break
        assert got["b"].is_set(), "a state put on B did not cross the TLS link to A"
        assert not got["rogue"].is_set(), "a router of another CA linked to A"
        for s in (on_a, on_b, on_r):
            s.close()
    finally:
        for router in (r, b, a):
            router.close()
