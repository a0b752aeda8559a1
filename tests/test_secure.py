"""Secure mode: the CA and certificates ``deploy.secure.init`` writes, the checks a process runs
at start (``check_identity``), the router's ACL, and (integration) mutual TLS + ACL over a real
Zenoh router on loopback."""

from __future__ import annotations

import contextlib
import ipaddress
import json
import os
import shutil
import socket
import stat
import threading
from collections.abc import Callable
from datetime import UTC, datetime, timedelta
from functools import partial
from pathlib import Path
from typing import Any

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from antiflock_agents.errors import ConfigError, SecurityError
from antiflock_agents.keys import RunKeys, any_run
from deploy import secure
from deploy.secure import SecureDir, acl_config, init, tls_endpoint

UAVS, HOSTS, MONITORS = 5, ("alpha", "b-2"), 2


# -- helpers -------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def made(tmp_path_factory: pytest.TempPathFactory) -> SecureDir:
    """One secure directory for the tests that only read it."""
    return init(tmp_path_factory.mktemp("sec") / "dir", uavs=UAVS, hosts=HOSTS, monitors=MONITORS)


@pytest.fixture
def sdir(made: SecureDir, tmp_path: Path) -> SecureDir:
    """A private copy of ``made``, for tests that break a file."""
    shutil.copytree(made.path, tmp_path / "copy")
    return SecureDir.load(tmp_path / "copy")


def mint(d: Path, cn: str, *, not_before: datetime | None = None, not_after: datetime | None = None,
         out: str | None = None) -> tuple[Path, Path]:
    """A certificate (and key) for ``cn`` signed by the CA of directory ``d``, written as ``out``."""
    ca = x509.load_pem_x509_certificate((d / "ca.pem").read_bytes())
    ca_key = serialization.load_pem_private_key((d / "ca.key").read_bytes(), None)
    assert isinstance(ca_key, ec.EllipticCurvePrivateKey)
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.now(UTC)
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
            .issuer_name(ca.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(not_before or now - timedelta(minutes=5))
            .not_valid_after(not_after or (not_before or now) + timedelta(days=1))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.SubjectAlternativeName([x509.DNSName(cn)]), critical=False)
            .sign(ca_key, hashes.SHA256()))
    name = out or cn
    (d / f"{name}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    (d / f"{name}.key").write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                                      serialization.NoEncryption()))
    return d / f"{name}.pem", d / f"{name}.key"


def ke_includes(outer: str, inner: str) -> bool:
    """Every key of ``inner`` is a key of ``outer`` (``*``: exactly one chunk, ``**``: any number).
    Written apart from the module's own matcher, to check it."""
    def inc(o: list[str], i: list[str]) -> bool:
        if not o:
            return not i
        if o[0] == "**":
            return inc(o[1:], i) or (bool(i) and inc(o, i[1:]))
        if not i or i[0] == "**":
            return False
        return (o[0] == "*" or o[0] == i[0]) and inc(o[1:], i[1:])
    return inc(outer.split("/"), inner.split("/"))


def rules_of(acl: dict[str, Any], identity: str) -> list[dict[str, Any]]:
    """The rules the ACL applies to the client whose certificate CN is ``identity``."""
    subjects = {s["id"] for s in acl["subjects"] if identity in s.get("cert_common_names", [])}
    ids = {r for p in acl["policies"] if subjects & set(p["subjects"]) for r in p["rules"]}
    return [r for r in acl["rules"] if r["id"] in ids]


def allowed(acl: dict[str, Any], identity: str, flow: str, message: str, key: str) -> bool:
    return any(r["permission"] == "allow" and flow in r["flows"] and message in r["messages"]
               and any(ke_includes(ke, key) for ke in r["key_exprs"]) for r in rules_of(acl, identity))


def security_error(fn: Callable[[], object]) -> str:
    with pytest.raises(SecurityError) as info:
        fn()
    message = str(info.value)
    assert "\n" not in message, message
    assert info.value.field == "--secure"
    return message


# -- 1. what init writes -------------------------------------------------------------------------------------------


def test_init_writes_every_file_with_its_mode_and_the_manifest_round_trips(made: SecureDir) -> None:
    d = made.path
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    names = made.identities()
    assert names == ["router", "world", *(f"agent-{i}" for i in range(UAVS)), "host-alpha", "host-b-2",
                     "monitor-0", "monitor-1"]
    for name in ["ca", *names]:
        assert stat.S_IMODE((d / f"{name}.key").stat().st_mode) == 0o600, name
        assert (d / f"{name}.key").read_text().startswith("-----BEGIN PRIVATE KEY-----")  # PKCS#8, unencrypted
        assert (d / f"{name}.pem").read_text().startswith("-----BEGIN CERTIFICATE-----")
    expected = {"ca.pem", "ca.key", "acl.json", "identities.json", *(f"{n}.{e}" for n in names for e in ("pem", "key"))}
    assert {p.name for p in d.iterdir()} == expected  # nothing else: no temporary file left behind
    assert json.loads((d / "acl.json").read_text()) == acl_config(UAVS, HOSTS, MONITORS)
    manifest = json.loads((d / "identities.json").read_text())
    assert manifest["version"] == 1 and manifest["uavs"] == UAVS and manifest["hosts"] == list(HOSTS)
    assert manifest["monitors"] == MONITORS and manifest["router_addresses"] == ["localhost", "127.0.0.1"]
    created = datetime.fromisoformat(manifest["created"])
    expires = datetime.fromisoformat(manifest["expires"])
    assert abs(created - datetime.now(UTC)) < timedelta(minutes=5)
    assert expires - created == timedelta(days=365)
    loaded = SecureDir.load(d)
    assert loaded == made
    assert (loaded.uavs, loaded.hosts, loaded.monitors, loaded.router_addresses) == (
        UAVS, HOSTS, MONITORS, ("localhost", "127.0.0.1"))
    for name in names:
        loaded.check_identity(name)
        assert loaded.files(name) == (d / f"{name}.pem", d / f"{name}.key")


def test_certificates_have_the_stated_profile(made: SecureDir) -> None:
    d = made.path
    ca = x509.load_pem_x509_certificate((d / "ca.pem").read_bytes())
    bc = ca.extensions.get_extension_for_class(x509.BasicConstraints).value
    assert bc.ca and bc.path_length == 0
    ku = ca.extensions.get_extension_for_class(x509.KeyUsage).value
    assert ku.key_cert_sign and ku.crl_sign and not ku.digital_signature
    assert ca.not_valid_after_utc - ca.not_valid_before_utc == timedelta(days=3650, minutes=5)
    ca_public = ca.public_key()
    assert isinstance(ca_public, ec.EllipticCurvePublicKey) and ca_public.curve.name == "secp256r1"
    serials = {ca.serial_number}
    for name in made.identities():
        cert = x509.load_pem_x509_certificate((d / f"{name}.pem").read_bytes())
        serials.add(cert.serial_number)
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        assert isinstance(cert.signature_hash_algorithm, hashes.SHA256)
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert set(eku) == {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}
        assert cert.extensions.get_extension_for_class(x509.KeyUsage).value.digital_signature
        lifetime = cert.not_valid_after_utc - cert.not_valid_before_utc
        assert lifetime == timedelta(days=365, minutes=5)
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        if name == "router":
            assert san.get_values_for_type(x509.DNSName) == ["localhost"]
            assert san.get_values_for_type(x509.IPAddress) == [ipaddress.ip_address("127.0.0.1")]
        else:
            assert san.get_values_for_type(x509.DNSName) == [name] and not san.get_values_for_type(x509.IPAddress)
    assert len(serials) == len(made.identities()) + 1


def test_router_addresses_are_sorted_into_dns_names_and_ip_addresses(tmp_path: Path) -> None:
    d = init(tmp_path / "d", uavs=1, monitors=0, router_addresses=("uav-gw.example.org", "10.0.0.7", "::1"),
             days=10, ca_days=20)
    cert = x509.load_pem_x509_certificate((d.path / "router.pem").read_bytes())
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.DNSName) == ["uav-gw.example.org"]
    assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["10.0.0.7", "::1"]
    assert cert.not_valid_after_utc - cert.not_valid_before_utc == timedelta(days=10, minutes=5)
    assert d.identities() == ["router", "world", "agent-0"]
    assert SecureDir.load(d.path).router_addresses == ("uav-gw.example.org", "10.0.0.7", "::1")


# -- 2. what check_identity refuses --------------------------------------------------------------------------------


def test_missing_certificate_key_or_ca(sdir: SecureDir) -> None:
    (sdir.path / "agent-0.pem").unlink()
    msg = security_error(lambda: sdir.check_identity("agent-0"))
    assert f"{sdir.path / 'agent-0.pem'}:" in msg and "missing" in msg
    (sdir.path / "agent-1.key").unlink()
    msg = security_error(lambda: sdir.check_identity("agent-1"))
    assert "agent-1.key" in msg and "private key is missing" in msg
    (sdir.path / "ca.pem").unlink()
    msg = security_error(lambda: sdir.check_identity("world"))
    assert "ca.pem" in msg and "missing" in msg


def test_unreadable_key(sdir: SecureDir) -> None:
    key = sdir.path / "world.key"
    key.unlink()
    key.mkdir()  # root reads any mode: a directory is unreadable as a file for everyone
    msg = security_error(lambda: sdir.check_identity("world"))
    assert "world.key" in msg and "unreadable" in msg


def test_expired_and_not_yet_valid_certificates(sdir: SecureDir) -> None:
    now = datetime.now(UTC)
    mint(sdir.path, "agent-0", not_before=now - timedelta(days=30), not_after=now - timedelta(days=1))
    msg = security_error(lambda: sdir.check_identity("agent-0"))
    assert "agent-0.pem" in msg and "expired" in msg
    assert (now - timedelta(days=1)).strftime("%Y-%m-%d") in msg  # says when
    mint(sdir.path, "agent-1", not_before=now + timedelta(days=2))
    msg = security_error(lambda: sdir.check_identity("agent-1"))
    assert "agent-1.pem" in msg and "not yet valid" in msg
    # the clock passed as ``now``: the directory's own certificates outside their validity
    msg = security_error(lambda: sdir.check_identity("world", now=now + timedelta(days=400)))
    assert "world.pem" in msg and "expired" in msg
    msg = security_error(lambda: sdir.check_identity("world", now=now - timedelta(hours=1)))
    assert "ca.pem" in msg and "not yet valid" in msg  # the CA is checked first: it is as young as the leaves
    sdir.check_identity("world", now=now + timedelta(days=364))


def test_certificate_of_another_ca(sdir: SecureDir, tmp_path: Path) -> None:
    other = init(tmp_path / "other", uavs=1, monitors=0)
    for ext in ("pem", "key"):
        shutil.copy(other.path / f"agent-0.{ext}", sdir.path / f"agent-0.{ext}")
    msg = security_error(lambda: sdir.check_identity("agent-0"))
    assert "agent-0.pem" in msg and "not signed by this directory's CA" in msg
    # the same subject and issuer name as ours (antiflock CA): only the signature tells them apart
    assert x509.load_pem_x509_certificate((sdir.path / "agent-0.pem").read_bytes()).issuer == \
        x509.load_pem_x509_certificate((sdir.path / "ca.pem").read_bytes()).subject


def test_certificate_of_another_identity(sdir: SecureDir) -> None:
    shutil.copy(sdir.path / "agent-1.pem", sdir.path / "agent-0.pem")
    msg = security_error(lambda: sdir.check_identity("agent-0"))
    assert "agent-0.pem" in msg and "'agent-1'" in msg and "'agent-0'" in msg and "CN" in msg


def test_key_not_matching_the_certificate(sdir: SecureDir) -> None:
    shutil.copy(sdir.path / "agent-1.key", sdir.path / "agent-0.key")
    msg = security_error(lambda: sdir.check_identity("agent-0"))
    assert "agent-0.key" in msg and "does not match" in msg
    assert security_error(lambda: sdir.files("agent-0")) == msg
    assert security_error(lambda: sdir.client_config("agent-0")) == msg  # client_config checks first


def test_unknown_identity(made: SecureDir) -> None:
    msg = security_error(lambda: made.check_identity("agent-7"))
    assert "agent-7" in msg and "unknown identity" in msg
    assert "agent-0..agent-4" in msg and "host-alpha" in msg and "monitor-0..monitor-1" in msg
    for bad in ("host-gamma", "monitor-2", "agent-5", "ca", "agent-01", ""):
        assert "unknown identity" in security_error(partial(made.check_identity, bad))


def test_corrupt_files(sdir: SecureDir) -> None:
    (sdir.path / "agent-0.pem").write_text("-----BEGIN CERTIFICATE-----\nnot base64\n-----END CERTIFICATE-----\n")
    msg = security_error(lambda: sdir.check_identity("agent-0"))
    assert "agent-0.pem" in msg and "not a PEM certificate" in msg
    (sdir.path / "agent-1.pem").write_bytes(os.urandom(300))
    assert "not a PEM certificate" in security_error(lambda: sdir.check_identity("agent-1"))
    (sdir.path / "agent-2.key").write_text("garbage\n")
    msg = security_error(lambda: sdir.check_identity("agent-2"))
    assert "agent-2.key" in msg and "not a PEM private key" in msg
    (sdir.path / "ca.pem").write_text("")
    msg = security_error(lambda: sdir.check_identity("agent-3"))
    assert "ca.pem" in msg and "not a PEM certificate" in msg


def test_load_refuses_a_missing_or_malformed_directory(tmp_path: Path, made: SecureDir) -> None:
    msg = security_error(lambda: SecureDir.load(tmp_path / "nowhere"))
    assert "nowhere" in msg and "no such secure directory" in msg
    (tmp_path / "empty").mkdir()
    msg = security_error(lambda: SecureDir.load(tmp_path / "empty"))
    assert "identities.json" in msg and "missing" in msg
    good = json.loads((made.path / "identities.json").read_text())
    bad_manifests: list[tuple[Any, str]] = [
        ("{", "not valid JSON"), ([], "not a JSON object"), ({**good, "version": 2}, "version"),
        ({**good, "uavs": 0}, "uavs"), ({**good, "uavs": "5"}, "uavs"), ({**good, "hosts": "alpha"}, "hosts"),
        ({**good, "hosts": ["no/slash"]}, "host name"), ({**good, "router_addresses": []}, "router_addresses"),
    ]
    bad_manifests += [("[" * 200_000, "not valid JSON"), (" " * (2 * 1024 * 1024), "larger than")]
    for i, (data, why) in enumerate(bad_manifests):
        d = tmp_path / f"bad{i}"
        d.mkdir()
        (d / "identities.json").write_text(data if isinstance(data, str) else json.dumps(data))
        msg = security_error(partial(SecureDir.load, d))
        assert "identities.json" in msg and why in msg, (data, msg)
    fifo = tmp_path / "fifo"  # read, it would wait for a writer for good
    fifo.mkdir()
    os.mkfifo(fifo / "identities.json")
    msg = security_error(partial(SecureDir.load, fifo))
    assert "identities.json" in msg and "FIFO" in msg, msg


# -- 3. the ACL ----------------------------------------------------------------------------------------------------


def test_acl_denies_by_default_and_is_well_formed() -> None:
    acl = acl_config(UAVS, HOSTS, MONITORS)
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert all(r["permission"] == "allow" for r in acl["rules"])  # nothing but exceptions to "deny"
    rule_ids = [r["id"] for r in acl["rules"]]
    subject_ids = [s["id"] for s in acl["subjects"]]
    assert len(set(rule_ids)) == len(rule_ids) and len(set(subject_ids)) == len(subject_ids)
    identities = ["router", "world", *(f"agent-{i}" for i in range(UAVS)), *(f"host-{h}" for h in HOSTS),
                  *(f"monitor-{j}" for j in range(MONITORS))]
    assert sorted(cn for s in acl["subjects"] for cn in s["cert_common_names"]) == sorted(identities)
    assert all(len(s["cert_common_names"]) == 1 for s in acl["subjects"])  # one subject per identity
    for p in acl["policies"]:
        assert set(p["rules"]) <= set(rule_ids) and set(p["subjects"]) <= set(subject_ids) and p["subjects"]
    assert {r for p in acl["policies"] for r in p["rules"]} == set(rule_ids)  # no rule left unused
    valid = {"put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
             "declare_liveliness_subscriber", "liveliness_query"}
    for r in acl["rules"]:
        assert set(r["messages"]) <= valid and set(r["flows"]) <= {"ingress", "egress"} and r["key_exprs"]
        assert all(ke.startswith("antiflock/*/") or ke == "antiflock/**" for ke in r["key_exprs"]), r
    # compact: rules are shared, not repeated (all monitors share one set; all agents share the common ones)
    monitor_policies = [p for p in acl["policies"] if "monitor-0" in p["subjects"]]
    assert len(monitor_policies) == 1 and monitor_policies[0]["subjects"] == ["monitor-0", "monitor-1"]
    assert json.dumps(acl) == json.dumps(acl_config(UAVS, HOSTS, MONITORS))  # deterministic


def test_agent_may_use_its_own_keys_only() -> None:
    acl = acl_config(UAVS, HOSTS, MONITORS)
    r = RunKeys("run-1")
    a3 = "agent-3"
    assert allowed(acl, a3, "ingress", "put", r.command(3))
    assert allowed(acl, a3, "ingress", "put", r.report(3))
    assert allowed(acl, a3, "ingress", "put", r.telemetry_agent(3))
    assert allowed(acl, a3, "ingress", "declare_subscriber", r.tick(3))
    assert allowed(acl, a3, "egress", "put", r.tick(3)) and allowed(acl, a3, "egress", "put", r.radio(3))
    assert allowed(acl, a3, "ingress", "liveliness_token", r.agent_alive(3, "ab12"))
    assert allowed(acl, a3, "ingress", "declare_liveliness_subscriber", r.all_worlds_alive)
    assert allowed(acl, a3, "egress", "liveliness_token", r.world_alive("ab12"))
    assert allowed(acl, a3, "ingress", "query", r.world_scenario)
    # no rule of agent-3 covers agent-4's keys (nor any other's)
    k = any_run()
    for key in (k.command(4), k.report(4), k.telemetry_agent(4), k.tick(4), k.radio(4), k.agent_alive(4, "*"),
                k.all_commands, k.telemetry_swarm, k.supervisor_request):
        for rule in rules_of(acl, a3):
            if "put" in rule["messages"] or ("liveliness_token" in rule["messages"] and "ingress" in rule["flows"]):
                assert not any(ke_includes(ke, key) for ke in rule["key_exprs"]), (rule["id"], key)
    for message, key in (("put", r.command(4)), ("put", r.tick(3)), ("put", r.world_status),
                         ("put", r.supervisor_reply), ("declare_subscriber", r.tick(4)),
                         ("declare_subscriber", r.all_commands), ("declare_subscriber", r.telemetry_all),
                         ("liveliness_token", r.agent_alive(4, "ab12")), ("liveliness_token", r.world_alive("ab")),
                         ("declare_queryable", r.world_scenario), ("declare_liveliness_subscriber", r.all_alive),
                         ("delete", r.command(3))):
        assert not allowed(acl, a3, "ingress", message, key), (message, key)
    assert not allowed(acl, a3, "egress", "put", r.tick(4))
    assert not allowed(acl, a3, "egress", "liveliness_token", r.agent_alive(4, "ab12"))


def test_world_hosts_monitors_and_routers() -> None:
    acl = acl_config(UAVS, HOSTS, MONITORS)
    r = RunKeys("r")
    for key in (r.tick(2), r.radio(4), r.world_status, r.supervisor_request, r.telemetry_swarm, r.telemetry_uav(3),
                r.telemetry_events, r.telemetry_coverage, r.telemetry_scenario):
        assert allowed(acl, "world", "ingress", "put", key), key
        # a publisher must hear of its subscribers, or it is silently cut off
        assert allowed(acl, "world", "egress", "declare_subscriber", key), key
    # ... including those declared with wildcards (a monitor on telemetry/**)
    assert allowed(acl, "world", "egress", "declare_subscriber", r.telemetry_all)
    assert allowed(acl, "agent-1", "egress", "declare_subscriber", r.all_commands)  # the world's subscriber
    assert allowed(acl, "agent-1", "egress", "declare_subscriber", r.telemetry_all)
    for key in (r.all_commands, r.all_reports, r.supervisor_reply, r.all_agent_telemetry):
        assert allowed(acl, "world", "ingress", "declare_subscriber", key)
        assert allowed(acl, "world", "egress", "put", key.replace("*", "2"))
    assert allowed(acl, "world", "ingress", "liveliness_token", r.world_alive("ab"))
    assert not allowed(acl, "world", "ingress", "liveliness_token", r.agent_alive(0, "ab"))
    assert allowed(acl, "world", "ingress", "declare_liveliness_subscriber", r.all_alive)
    assert allowed(acl, "world", "ingress", "liveliness_query", r.all_alive)
    assert allowed(acl, "world", "ingress", "declare_queryable", r.world_scenario)
    assert allowed(acl, "world", "ingress", "reply", r.world_scenario)
    assert allowed(acl, "world", "egress", "query", r.world_scenario)
    assert not allowed(acl, "world", "ingress", "put", r.command(0))
    assert allowed(acl, "agent-0", "egress", "declare_queryable", r.world_scenario)
    assert allowed(acl, "agent-0", "egress", "reply", r.world_scenario)

    assert allowed(acl, "host-alpha", "ingress", "put", r.supervisor_reply)
    assert allowed(acl, "host-alpha", "ingress", "declare_subscriber", r.supervisor_request)
    assert allowed(acl, "host-alpha", "ingress", "liveliness_token", r.supervisor_alive("alpha", "ab"))
    assert not allowed(acl, "host-alpha", "ingress", "liveliness_token", r.supervisor_alive("b-2", "ab"))
    assert not allowed(acl, "host-alpha", "ingress", "put", r.supervisor_request)
    assert not allowed(acl, "host-alpha", "ingress", "put", r.command(0))
    assert allowed(acl, "host-alpha", "ingress", "query", r.world_scenario)
    assert not allowed(acl, "host-alpha", "ingress", "declare_subscriber", r.tick(0))

    for monitor in ("monitor-0", "monitor-1"):
        rules = rules_of(acl, monitor)
        # nothing it may send: it receives puts and tokens (egress) and nothing else
        sent = {m for rule in rules if "ingress" in rule["flows"] for m in rule["messages"]}
        assert sent == {"declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"}
        received = {m for rule in rules if "egress" in rule["flows"] for m in rule["messages"]}
        assert received == {"put", "liveliness_token"}
        assert allowed(acl, monitor, "ingress", "declare_subscriber", r.telemetry_all)
        assert allowed(acl, monitor, "egress", "put", r.telemetry_uav(4))
        assert allowed(acl, monitor, "ingress", "declare_liveliness_subscriber", r.all_alive)
        assert allowed(acl, monitor, "ingress", "liveliness_query", any_run().all_alive)
        assert not allowed(acl, monitor, "ingress", "declare_subscriber", r.tick(0))
        assert not allowed(acl, monitor, "egress", "put", r.command(0))

    for message in ("put", "declare_subscriber", "liveliness_token", "query", "reply", "delete"):
        for flow in ("ingress", "egress"):
            assert allowed(acl, "router", flow, message, r.command(3))
    assert not allowed(acl, "intruder", "ingress", "put", r.command(3))  # an unknown CN: nothing


def test_acl_rule_ids_do_not_depend_on_counts() -> None:
    one = {r["id"] for r in acl_config(1, ("solo",), 1)["rules"]}
    assert {"agents-pub-out", "agent-0-pub-in", "hosts-pub-in", "host-solo-token-in", "monitors-sub-in",
            "router-all"} <= one
    many = acl_config(3, ("a", "b"), 0)
    assert not any(r["id"].startswith("monitor") for r in many["rules"])
    assert {"agent-2-sub-in", "host-b-watch-in"} <= {r["id"] for r in many["rules"]}
    big = acl_config(300, (), 1)
    assert len(big["subjects"]) == 303 and allowed(big, "agent-299", "ingress", "put", RunKeys("r").command(299))


def test_key_expression_matchers_agree() -> None:
    cases = ["antiflock/*/agent/*/command", "antiflock/*/agent/3/command", "antiflock/**", "antiflock/*/telemetry/**",
             "antiflock/r/telemetry/agent/3", "antiflock/*/alive/agent/3/*", "antiflock/*/alive/**", "a/**/b", "a/b",
             "a/*/b", "**"]
    for a in cases:
        for b in cases:
            ca, cb = a.split("/"), b.split("/")
            assert secure._chunks_include(ca, cb) == ke_includes(a, b), (a, b)
            if ke_includes(a, b) or ke_includes(b, a):
                assert secure._chunks_intersect(ca, cb), (a, b)
    assert not secure._chunks_intersect(["antiflock", "*", "agent", "3", "x"], ["antiflock", "*", "agent", "4", "*"])
    assert secure._chunks_intersect(["a", "**", "c"], ["a", "*", "b", "**"])


# -- 4. init refusals, atomic writes -------------------------------------------------------------------------------


def test_init_refuses_an_existing_ca_unless_forced(tmp_path: Path) -> None:
    d = init(tmp_path / "d", uavs=1, monitors=0)
    before = (d.path / "ca.pem").read_bytes()
    with pytest.raises(SecurityError, match="already holds a CA"):
        init(tmp_path / "d", uavs=2, monitors=0)
    assert (d.path / "ca.pem").read_bytes() == before and SecureDir.load(d.path).uavs == 1
    again = init(tmp_path / "d", uavs=2, monitors=0, force=True)
    assert (d.path / "ca.pem").read_bytes() != before and again.uavs == 2
    for name in again.identities():
        again.check_identity(name)  # every certificate re-issued by the new CA
    (tmp_path / "file").write_text("x")
    with pytest.raises(SecurityError, match="not a directory"):
        init(tmp_path / "file", uavs=1)
    loose = tmp_path / "loose"
    loose.mkdir(mode=0o755)
    init(loose, uavs=1)  # an existing empty directory is used, and closed to others
    assert stat.S_IMODE(loose.stat().st_mode) == 0o700
    theirs = tmp_path / "theirs"  # somebody's directory: not made private and filled with keys
    theirs.mkdir(mode=0o755)
    (theirs / "notes.txt").write_text("mine")
    with pytest.raises(SecurityError, match="holds files secure init does not write"):
        init(theirs, uavs=1)
    assert stat.S_IMODE(theirs.stat().st_mode) == 0o755 and sorted(os.listdir(theirs)) == ["notes.txt"]
    left = tmp_path / "left"  # what a SIGKILLed init leaves: keys, and the temporary file of the next
    left.mkdir()
    (left / "agent-0.key").write_bytes(b"x")
    (left / ".agent-1.key.ab12cd_x.tmp").write_bytes(b"")
    init(left, uavs=2, monitors=0).check_identity("agent-1")
    assert not list(left.glob(".*.tmp"))  # the half-written file is gone
    with pytest.raises(SecurityError, match="no directory given"):
        init("", uavs=1)


@pytest.mark.parametrize(("kwargs", "field", "words"), [
    ({"uavs": 0}, "--uavs", "from 1"),
    ({"uavs": -3}, "--uavs", "from 1"),
    ({"uavs": True}, "--uavs", "whole number"),
    ({"uavs": 2, "monitors": -1}, "--monitors", "from 0"),
    ({"uavs": 2, "hosts": ["ok", "bad/name"]}, "--hosts", "'bad/name'"),
    ({"uavs": 2, "hosts": ["a b"]}, "--hosts", "not allowed"),
    ({"uavs": 2, "hosts": [""]}, "--hosts", "not allowed"),
    ({"uavs": 2, "hosts": ["x" * 33]}, "--hosts", "1 to 32"),
    ({"uavs": 2, "hosts": ["a", "a"]}, "--hosts", "repeat"),
    ({"uavs": 2, "router_addresses": []}, "--router-address", "at least one"),
    ({"uavs": 2, "router_addresses": ["bad name!"]}, "--router-address", "not a DNS name"),
    ({"uavs": 2, "days": 400, "ca_days": 300}, "--days", "outlive"),
    ({"uavs": 2, "days": 0}, "--days", "from 1"),
])
def test_init_refuses_bad_arguments(tmp_path: Path, kwargs: dict[str, Any], field: str, words: str) -> None:
    with pytest.raises(SecurityError) as info:
        init(tmp_path / "d", **kwargs)
    assert isinstance(info.value, ConfigError) and info.value.field == field and words in info.value.reason
    assert not (tmp_path / "d").exists()  # refused before anything is written


def test_interrupted_init_leaves_no_half_file_and_no_ca(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    real_replace = os.replace
    calls = []

    def failing_replace(src: str, dst: str) -> None:
        calls.append(dst)
        if len(calls) == 6:
            raise OSError(28, "No space left on device")
        real_replace(src, dst)

    monkeypatch.setattr(secure.os, "replace", failing_replace)
    with pytest.raises(SecurityError, match="No space left on device"):
        init(tmp_path / "d", uavs=3, monitors=0)
    monkeypatch.undo()
    names = sorted(p.name for p in (tmp_path / "d").iterdir())
    assert not [n for n in names if n.endswith(".tmp") or n.startswith(".")], names  # temp file removed
    assert "ca.pem" not in names and "identities.json" not in names  # the CA certificate comes last
    for p in (tmp_path / "d").iterdir():  # what is there is whole
        data = p.read_bytes()
        if p.suffix == ".pem":
            x509.load_pem_x509_certificate(data)
        else:
            serialization.load_pem_private_key(data, None)
    d = init(tmp_path / "d", uavs=3, monitors=0)  # no CA yet: a second try needs no --force
    for name in d.identities():
        d.check_identity(name)


# -- configs and endpoints -----------------------------------------------------------------------------------------


def test_tls_endpoint() -> None:
    assert tls_endpoint("tcp/1.2.3.4:7447") == "tls/1.2.3.4:7447"
    assert tls_endpoint("tls/router.example:7447") == "tls/router.example:7447"
    assert tls_endpoint("tcp/[::1]:7447") == "tls/[::1]:7447"
    for bad in ("udp/1.2.3.4:7447", "1.2.3.4:7447", "tcp/", "quic/1.2.3.4:7447", ""):
        with pytest.raises(ValueError, match="tls/"):
            tls_endpoint(bad)


def test_client_and_router_configs_apply_to_zenoh(made: SecureDir) -> None:
    import zenoh

    client = dict(made.client_config("agent-2"))
    assert client == {
        "transport/link/tls/root_ca_certificate": json.dumps(str(made.path / "ca.pem")),
        "transport/link/tls/connect_private_key": json.dumps(str(made.path / "agent-2.key")),
        "transport/link/tls/connect_certificate": json.dumps(str(made.path / "agent-2.pem")),
        "transport/link/tls/enable_mtls": "true",
    }
    assert all(Path(json.loads(v)).is_absolute() for k, v in client.items() if not k.endswith("mtls"))
    router = dict(made.router_config())
    pem, key = json.dumps(str(made.path / "router.pem")), json.dumps(str(made.path / "router.key"))
    assert router["transport/link/tls/listen_certificate"] == router["transport/link/tls/connect_certificate"] == pem
    assert router["transport/link/tls/listen_private_key"] == router["transport/link/tls/connect_private_key"] == key
    assert router["transport/link/tls/enable_mtls"] == "true"
    assert json.loads(router["access_control"]) == acl_config(UAVS, HOSTS, MONITORS)
    for pairs in (made.client_config("world"), made.router_config()):
        conf = zenoh.Config()
        for k, v in pairs:
            conf.insert_json5(k, v)  # Zenoh accepts every key and value, the ACL included
        assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True


# -- 5. real mTLS + ACL over Zenoh ---------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Seen:
    """Keys (or payloads) seen in Zenoh callbacks, with an event per awaited value."""

    def __init__(self) -> None:
        self.items: list[str] = []
        self.lock = threading.Lock()
        self.cond = threading.Condition(self.lock)

    def add(self, item: str) -> None:
        with self.cond:
            self.items.append(item)
            self.cond.notify_all()

    def wait_for(self, item: str, timeout: float = 10.0) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: item in self.items, timeout)

    def __contains__(self, item: str) -> bool:
        with self.lock:
            return item in self.items


def matched(pub: Any, timeout: float = 10.0) -> bool:
    """Wait until the router has told this publisher that a subscriber matches it."""
    event = threading.Event()
    listener = pub.declare_matching_listener(lambda status: event.set() if status.matching else None)
    try:
        return bool(pub.matching_status.matching) or event.wait(timeout)
    finally:
        listener.undeclare()


@pytest.mark.integration
def test_mtls_and_acl_over_a_real_router(tmp_path: Path) -> None:
    import zenoh

    from antiflock_agents.bus import zenoh_config

    d = init(tmp_path / "sec", uavs=2, monitors=1)
    other = init(tmp_path / "other", uavs=2, monitors=0)
    endpoint = tls_endpoint(f"tcp/127.0.0.1:{free_port()}")
    k = RunKeys("r")
    sessions: list[Any] = []
    keep: list[Any] = []  # every declaration, alive until the sessions close

    def open_as(overrides: list[tuple[str, str]], mode: str = "client") -> Any:
        router = mode == "router"  # it listens where the clients connect; multicast scouting off, as in every run
        conf = zenoh_config(mode=mode, listen=[endpoint] if router else (), connect=() if router else [endpoint],
                            overrides=overrides)
        session = zenoh.open(conf)
        sessions.append(session)
        return session

    try:
        open_as(d.router_config(), mode="router")
        world, a0, a1 = (open_as(d.client_config(n)) for n in ("world", "agent-0", "agent-1"))
        a1_zid = str(a1.info.zid())

        # agents -> world: agent-0 publishes before the world subscribes (told of it by the router)
        commands = Seen()
        p0 = a0.declare_publisher(k.command(0))
        keep.append(world.declare_subscriber(k.all_commands, lambda s: commands.add(s.payload.to_bytes().decode())))
        assert matched(p0), "agent-0's publisher never heard of the world's agent/*/command subscriber"
        p0.put(b"agent-0 own")
        assert commands.wait_for("agent-0 own")
        forged = a1.declare_publisher(k.command(0))
        own1 = a1.declare_publisher(k.command(1))
        assert matched(forged) and matched(own1)  # the forgery leaves agent-1: the router must drop it
        forged.put(b"forged by agent-1")
        a1.put(k.command(0), b"forged again")
        own1.put(b"agent-1 own")  # sent after the forgeries, on the same link: once it is in, so would they be
        assert commands.wait_for("agent-1 own")
        assert not commands.wait_for("forged by agent-1", timeout=1.0) and "forged again" not in commands

        # world -> agents: agent-1 subscribes to agent-0's ticks too, but only its own arrive
        ticks0, ticks1 = Seen(), Seen()
        keep.append(a0.declare_subscriber(k.tick(0), lambda s: ticks0.add(s.payload.to_bytes().decode())))
        keep.append(a1.declare_subscriber(k.tick(0), lambda s: ticks1.add(str(s.key_expr))))
        keep.append(a1.declare_subscriber(k.tick(1), lambda s: ticks1.add(str(s.key_expr))))
        t0, t1 = world.declare_publisher(k.tick(0)), world.declare_publisher(k.tick(1))
        assert matched(t0) and matched(t1)
        t0.put(b"tick 0")
        t1.put(b"tick 1")
        assert ticks0.wait_for("tick 0") and ticks1.wait_for(k.tick(1))
        assert not ticks1.wait_for(k.tick(0), timeout=1.0)

        # liveliness: agent-1 cannot claim agent-0's identity; its own token and agent-0's are seen
        alive = Seen()
        keep.append(world.liveliness().declare_subscriber(
            k.all_alive, lambda s: alive.add(f"{str(s.kind).rsplit('.', 1)[-1]} {s.key_expr}"), history=True))
        keep.append(a1.liveliness().declare_token(k.agent_alive(0, a1_zid)))  # a token is withdrawn when dropped
        keep.append(a1.liveliness().declare_token(k.agent_alive(1, a1_zid)))
        tok0 = a0.liveliness().declare_token(k.agent_alive(0, str(a0.info.zid())))
        assert alive.wait_for(f"PUT {k.agent_alive(1, a1_zid)}")
        assert alive.wait_for(f"PUT {k.agent_alive(0, str(a0.info.zid()))}")
        tok0.undeclare()
        assert alive.wait_for(f"DELETE {k.agent_alive(0, str(a0.info.zid()))}")
        assert f"PUT {k.agent_alive(0, a1_zid)}" not in alive
        queried = {str(r.ok.key_expr) for r in world.liveliness().get(k.all_alive, timeout=5) if r.ok}
        assert k.agent_alive(1, a1_zid) in queried and k.agent_alive(0, a1_zid) not in queried

        # the scenario queryable: the world holds it, an agent gets the reply
        keep.append(world.declare_queryable(k.world_scenario, lambda q: q.reply(q.key_expr, b"scenario")))
        replies: list[bytes] = []
        for _ in range(50):  # until the queryable's declaration has reached the router (bounded)
            replies = [r.ok.payload.to_bytes() for r in a0.get(k.world_scenario, timeout=0.2) if r.ok]
            if replies:
                break
        assert replies == [b"scenario"]

        # a certificate of another CA: no session at all (also when it trusts our CA)
        with pytest.raises(zenoh.ZError):
            open_as(other.client_config("agent-0"))
        rogue = other.client_config("agent-0")
        rogue[0] = ("transport/link/tls/root_ca_certificate", json.dumps(str(d.path / "ca.pem")))
        with pytest.raises(zenoh.ZError):
            open_as(rogue)
        # a certificate of our CA with a name the ACL does not know: connected, and allowed nothing
        cert, key = mint(d.path, "intruder")
        mine = {"transport/link/tls/connect_certificate": json.dumps(str(cert)),
                "transport/link/tls/connect_private_key": json.dumps(str(key))}
        intruder = open_as([(a, mine.get(a, b)) for a, b in d.client_config("agent-0")])
        seen_by_intruder = Seen()
        keep.append(intruder.declare_subscriber(k.tick(0), lambda s: seen_by_intruder.add(str(s.key_expr))))
        intruder.put(k.command(0), b"intruder")
        t0.put(b"tick 0 again")
        own1.put(b"agent-1 again")
        assert ticks0.wait_for("tick 0 again")
        assert commands.wait_for("agent-1 again")
        assert not commands.wait_for("intruder", timeout=1.0) and k.tick(0) not in seen_by_intruder
    finally:
        for session in reversed(sessions):
            with contextlib.suppress(Exception):
                session.close()

