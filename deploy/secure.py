"""Secure mode: a certificate authority per deployment, mutual TLS, and the router's access control.

Threat model. Without it, anything that can reach the router's port can publish on any key:
command a UAV it does not fly, forge a tick, claim another process's liveliness identity, or
read everything. In secure mode every process connects over TLS with its own certificate
(mutual TLS): the router accepts only certificates signed by this directory's CA, names each
client by its certificate's common name (CN), and applies an access-control list (ACL) that
lets each identity use only its own keys: ``agent-3`` publishes ``agent/3/command`` but not
``agent/4/command``, hears ``world/tick/3`` but not ``world/tick/4``, and holds only
``alive/agent/3/*`` tokens. What it does not protect against: a stolen private key (whoever
holds ``agent-3.key`` *is* agent 3 until the certificates expire; there is no revocation
list), a compromised router (it sees and may alter everything), or the holder of ``ca.key``
(who can mint any identity). Keep ``ca.key`` off the machines that run processes: each
machine needs ``ca.pem``, ``identities.json`` and the ``.pem``/``.key`` of the identities it
runs. Payloads are not signed end to end; integrity rests on TLS hop by hop through the router.

Layout of a secure directory (``antiflock secure init DIR --uavs N --hosts a,b --monitors M``)::

    DIR/                      mode 0700
      ca.pem, ca.key          the CA (EC P-256, self-signed, CA:true pathlen 0)
      router.pem, router.key  the router's TLS certificate; SANs = the router's addresses
      world.pem, world.key
      agent-<i>.pem/.key      i in 0..N-1
      host-<name>.pem/.key    one per supervisor host
      monitor-<j>.pem/.key    j in 0..M-1
      acl.json                the router's ``access_control`` object (as router_config() applies it)
      identities.json         the manifest: uavs, hosts, monitors, router_addresses, created, expires, version

Every ``.key`` is mode 0600, unencrypted PEM PKCS#8; every file is written through a temporary
file renamed into place, so an interrupted ``init`` never leaves half a file under its final
name. The ACL is derived from the key builders of :mod:`antiflock_agents.keys`, never typed.
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import os
import re
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from antiflock_agents.errors import SecurityError

try:  # the optional extra antiflock[secure]
    from cryptography import x509
    from cryptography.exceptions import InvalidSignature, UnsupportedAlgorithm
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
except ImportError:  # pragma: no cover - depends on the installation
    raise SecurityError("--secure", "secure mode needs the 'cryptography' package: "
                                    "pip install 'antiflock[secure]'") from None
from antiflock_agents.keys import ROOT, any_run, valid_host

__all__ = ["MANIFEST", "MANIFEST_VERSION", "SecureDir", "acl_config", "init", "tls_endpoint"]

FIELD = "--secure"
MANIFEST = "identities.json"
MANIFEST_VERSION = 1
ACL_FILE = "acl.json"
CA = "ca"
ROUTER = "router"
WORLD = "world"
CLOCK_SKEW = timedelta(minutes=5)  # notBefore lies this far in the past: a peer whose clock is behind still accepts
MAX_UAVS = 999_999  # what antiflock_agents.keys parses as a UAV id
_DNS = re.compile(r"^(?=.{1,253}$)[A-Za-z0-9_]([A-Za-z0-9_-]{0,61}[A-Za-z0-9_])?(\.[A-Za-z0-9_]([A-Za-z0-9_-]{0,61}"
                  r"[A-Za-z0-9_])?)*\.?$")
_TLS = "transport/link/tls"

# The nine message kinds of Zenoh's access control.
PUT = "put"
DELETE = "delete"
DECLARE_SUBSCRIBER = "declare_subscriber"
QUERY = "query"
DECLARE_QUERYABLE = "declare_queryable"
REPLY = "reply"
LIVELINESS_TOKEN = "liveliness_token"
DECLARE_LIVELINESS_SUBSCRIBER = "declare_liveliness_subscriber"
LIVELINESS_QUERY = "liveliness_query"
ALL_MESSAGES = (PUT, DELETE, DECLARE_SUBSCRIBER, QUERY, DECLARE_QUERYABLE, REPLY, LIVELINESS_TOKEN,
                DECLARE_LIVELINESS_SUBSCRIBER, LIVELINESS_QUERY)
INGRESS = "ingress"  # from the client into the router
EGRESS = "egress"  # from the router to the client

# What each way of using a key needs, as (suffix, flow, messages). A publisher must also be told
# (egress declare_subscriber) that someone subscribes, or Zenoh never sends its puts anywhere; a
# querier must hear of the queryable (egress declare_queryable) and get its replies; a liveliness
# watcher gets the tokens (egress liveliness_token) both for its subscriber and for its queries.
_VERBS: dict[str, tuple[tuple[str, str, tuple[str, ...]], ...]] = {
    "pub": (("in", INGRESS, (PUT,)), ("out", EGRESS, (DECLARE_SUBSCRIBER,))),
    "sub": (("in", INGRESS, (DECLARE_SUBSCRIBER,)), ("out", EGRESS, (PUT,))),
    "token": (("in", INGRESS, (LIVELINESS_TOKEN,)),),
    "watch": (("in", INGRESS, (DECLARE_LIVELINESS_SUBSCRIBER, LIVELINESS_QUERY)), ("out", EGRESS, (LIVELINESS_TOKEN,))),
    "query": (("in", INGRESS, (QUERY,)), ("out", EGRESS, (DECLARE_QUERYABLE, REPLY))),
    "queryable": (("in", INGRESS, (DECLARE_QUERYABLE, REPLY)), ("out", EGRESS, (QUERY,))),
}
# Declarations the router forwards carry the *declarer's* key expression, and Zenoh allows a message
# only if one rule's key expression includes it: agent-3's command publisher is told of the world's
# subscriber on ``agent/*/command`` (and a monitor's on ``telemetry/**``), which ``agent/3/command``
# does not include. So the egress rule of these verbs also lists the keys of the other side's rules
# that intersect the verb's own keys (metadata only: who listens where, never the data).
_PEER = {"pub": "sub", "query": "queryable", "queryable": "query"}
_VERB_ORDER = [(verb, suffix) for verb, parts in _VERBS.items() for suffix, _, _ in parts]


def _fail(reason: str, field: str = FIELD) -> SecurityError:
    """A SecurityError with a one-line reason (an exception text from a library may hold newlines)."""
    return SecurityError(field, " ".join(str(reason).split()))


def _utc(t: datetime | None) -> datetime:
    if t is None:
        return datetime.now(UTC)
    return t if t.tzinfo is not None else t.replace(tzinfo=UTC)


def _iso(t: datetime) -> str:
    return t.astimezone(UTC).replace(microsecond=0).isoformat().replace("+00:00", "Z")


# -- the access-control list ---------------------------------------------------------------------------------------


_Grants = list[tuple[str, list[str]]]  # (verb, key expressions)


@dataclass(frozen=True)
class _Group:
    """Subjects sharing rules. ``family``: the group whose subjects are all this group's kind
    (``agents`` for ``agent-3``); a rule identical for every member of the family is kept once, there."""

    name: str
    members: list[str]
    grants: _Grants
    family: str | None = None


def _grants(uavs: int, hosts: Sequence[str], monitors: int) -> list[_Group]:
    """Who may do what, group by group; a subject may be in several groups (its own and shared ones)."""
    k = any_run()
    alive_world = k.all_worlds_alive
    world_pub = [f"{k.base}/world/tick/*", f"{k.base}/world/radio/*", k.world_status, k.supervisor_request,
                 k.telemetry_swarm, f"{k.base}/telemetry/uav/*", k.telemetry_events, k.telemetry_coverage,
                 k.telemetry_scenario]
    agents = [f"agent-{i}" for i in range(uavs)]
    host_ids = [f"host-{h}" for h in hosts]
    groups = [
        _Group(WORLD, [WORLD], [
            ("pub", world_pub),
            ("sub", [k.all_commands, k.all_reports, k.supervisor_reply, k.all_agent_telemetry]),
            ("token", [alive_world]),
            ("watch", [k.all_alive]),
            ("queryable", [k.world_scenario]),
        ]),
        # what every agent and every host does alike: follow the world's liveliness, ask it for the scenario
        _Group("participants", agents + host_ids, [("watch", [alive_world]), ("query", [k.world_scenario])]),
        _Group("agents", agents, [("sub", [k.world_status])]),
    ]
    groups += [_Group(name, [name], [
        ("pub", [k.command(i), k.report(i), k.telemetry_agent(i)]),
        ("sub", [k.tick(i), k.radio(i)]),
        ("token", [k.agent_alive_any(i)]),
        ("watch", [k.agent_alive_any(i)]),
    ], family="agents") for i, name in enumerate(agents)]
    groups.append(_Group("hosts", host_ids, [("pub", [k.supervisor_reply]), ("sub", [k.supervisor_request])]))
    groups += [_Group(name, [name], [
        ("token", [k.supervisor_alive_any(host)]),
        ("watch", [k.supervisor_alive_any(host)]),
    ], family="hosts") for host, name in zip(hosts, host_ids, strict=True)]
    groups.append(_Group("monitors", [f"monitor-{j}" for j in range(monitors)],
                         [("sub", [k.telemetry_all]), ("watch", [k.all_alive])]))
    return [g for g in groups if g.members]


def _chunks_intersect(a: Sequence[str], b: Sequence[str]) -> bool:
    """Whether two key expressions (as chunks; ``*`` one chunk, ``**`` any number) share a key."""
    if "**" not in a and "**" not in b:  # the usual case, without recursion
        return len(a) == len(b) and all(x == y or x == "*" or y == "*" for x, y in zip(a, b, strict=True))
    if not a or not b:
        return all(c == "**" for c in (*a, *b))
    if a[0] == "**":
        return _chunks_intersect(a[1:], b) or _chunks_intersect(a, b[1:])
    if b[0] == "**":
        return _chunks_intersect(a, b[1:]) or _chunks_intersect(a[1:], b)
    return (a[0] == b[0] or "*" in (a[0], b[0])) and _chunks_intersect(a[1:], b[1:])


def _chunks_include(outer: Sequence[str], inner: Sequence[str]) -> bool:
    """Whether every key of ``inner`` is a key of ``outer``."""
    if not outer:
        return not inner
    if outer[0] == "**":
        return _chunks_include(outer[1:], inner) or (bool(inner) and _chunks_include(outer, inner[1:]))
    if not inner or inner[0] == "**" or (outer[0] != "*" and outer[0] != inner[0]):
        return False
    return _chunks_include(outer[1:], inner[1:])


class _KeyIndex:
    """Key expressions, to find those that intersect a given one without comparing it to each."""

    def __init__(self, keys: Sequence[str]) -> None:
        self.trie: dict[str, Any] = {}  # chunk -> subtrie; "" -> the keys ending there (no chunk is empty)
        self.globs: list[tuple[str, list[str]]] = []  # keys with "**": few, compared one by one
        for key in dict.fromkeys(keys):
            chunks = key.split("/")
            if "**" in chunks:
                self.globs.append((key, chunks))
                continue
            node = self.trie
            for c in chunks:
                node = node.setdefault(c, {})
            node.setdefault("", []).append(key)

    def intersecting(self, key: str) -> list[str]:
        chunks = key.split("/")
        found = [k for k, g in self.globs if _chunks_intersect(chunks, g)]
        if "**" in chunks:
            return found + [k for k in self._all(self.trie) if _chunks_intersect(chunks, k.split("/"))]
        nodes = [self.trie]
        for c in chunks:
            nodes = [n[x] for n in nodes for x in ([y for y in n if y] if c == "*" else (c, "*")) if x in n]
        return found + [k for n in nodes for k in n.get("", [])]

    def _all(self, node: dict[str, Any]) -> list[str]:
        return [k for c, n in node.items() for k in (n if c == "" else self._all(n))]


def _widen(own: list[str], peers: _KeyIndex) -> list[str]:
    """``own`` plus each key of ``peers`` that intersects one of ``own``, less the keys another one includes."""
    keys = list(dict.fromkeys([*own, *(p for o in own for p in peers.intersecting(o))]))
    return [a for a in keys if not any(b != a and _chunks_include(b.split("/"), a.split("/")) for b in keys)]


_Built = dict[str, dict[tuple[str, str], tuple[str, tuple[str, ...], tuple[str, ...]]]]


def _build(groups: list[_Group]) -> _Built:
    """Every group's rules: group -> (verb, suffix) -> (flow, messages, key expressions)."""
    by_verb: dict[str, list[str]] = {}
    for g in groups:
        for verb, keys in g.grants:
            by_verb.setdefault(verb, []).extend(keys)
    index = {verb: _KeyIndex(by_verb.get(peer, [])) for verb, peer in _PEER.items()}
    built: _Built = {}
    for g in groups:
        mine = built.setdefault(g.name, {})
        for verb, keys in g.grants:
            for suffix, flow, messages in _VERBS[verb]:
                rule_keys = _widen(keys, index[verb]) if flow == EGRESS and verb in index else keys
                mine[(verb, suffix)] = (flow, messages, tuple(rule_keys))
    return built


def _family_rules(groups: list[_Group], built: _Built) -> dict[str, set[tuple[str, str]]]:
    """For each family, the rules (verb, suffix) that are the same for all its members."""
    shared: dict[str, set[tuple[str, str]]] = {}
    for family in dict.fromkeys(g.family for g in groups if g.family):
        kin = [built[g.name] for g in groups if g.family == family]
        shared[family] = {rk for rk, rule in kin[0].items() if all(m.get(rk) == rule for m in kin)}
    return shared


def acl_config(uavs: int, hosts: Sequence[str], monitors: int) -> dict[str, Any]:
    """The router's ``access_control`` object: deny by default; each identity (certificate CN) may
    use its own keys only. Rule ids are ``<group>-<verb>-<in|out>``: groups ``world``, ``agent-<i>``,
    ``host-<name>``, and the shared ``participants`` (agents and hosts), ``agents``, ``hosts``,
    ``monitors``; verbs ``pub``, ``sub``, ``token``, ``watch``, ``query``, ``queryable``; plus
    ``router-all`` for meshed routers. One subject per identity, one policy per group."""
    _check_counts(uavs, hosts, monitors)
    groups = _grants(uavs, hosts, monitors)
    built = _build(groups)
    # Which per-member rules a family shares is decided on two members of each kind, so that the
    # rule ids do not depend on how many there are (with one agent, all of agent-0's would look shared).
    probe = _grants(2, ("probe-a", "probe-b"), monitors)
    for family, kinds in _family_rules(probe, _build(probe)).items():
        kin = [built[g.name] for g in groups if g.family == family]
        target = built.setdefault(family, {})
        for rk in (rk for rk in _VERB_ORDER if rk in kinds and kin):
            flow, messages, fkeys = kin[0][rk]
            if any(m[rk] != kin[0][rk] for m in kin):
                raise AssertionError(f"rule {family}-{rk[0]}-{rk[1]} differs between members")
            if rk in target:  # the family's own rule of that verb: the same subjects, so one rule with both
                fkeys = tuple(dict.fromkeys((*target[rk][2], *fkeys)))
            target[rk] = (flow, messages, fkeys)
            for m in kin:
                del m[rk]
    rules: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for g in groups:
        ids = []
        for (verb, suffix), (flow, messages, rkeys) in built[g.name].items():
            ids.append(f"{g.name}-{verb}-{suffix}")
            rules.append({"id": ids[-1], "permission": "allow", "flows": [flow], "messages": list(messages),
                          "key_exprs": list(rkeys)})
        if ids:
            policies.append({"rules": ids, "subjects": list(g.members)})
    rules.append({"id": "router-all", "permission": "allow", "flows": [INGRESS, EGRESS],
                  "messages": list(ALL_MESSAGES), "key_exprs": [f"{ROOT}/**"]})
    policies.append({"rules": ["router-all"], "subjects": [ROUTER]})
    subjects = [{"id": name, "cert_common_names": [name]} for name in _identities(uavs, hosts, monitors)]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def _identities(uavs: int, hosts: Sequence[str], monitors: int) -> list[str]:
    return [ROUTER, WORLD, *(f"agent-{i}" for i in range(uavs)), *(f"host-{h}" for h in hosts),
            *(f"monitor-{j}" for j in range(monitors))]


def _check_counts(uavs: int, hosts: Sequence[str], monitors: int) -> None:
    if isinstance(uavs, bool) or not isinstance(uavs, int) or not 1 <= uavs <= MAX_UAVS:
        raise _fail(f"must be a whole number from 1 to {MAX_UAVS}, got {uavs!r:.40}", "--uavs")
    if isinstance(monitors, bool) or not isinstance(monitors, int) or not 0 <= monitors <= 10_000:
        raise _fail(f"must be a whole number from 0 to 10000, got {monitors!r:.40}", "--monitors")
    if isinstance(hosts, str):
        raise TypeError("hosts must be a sequence of names, not one string")
    for h in hosts:
        if not valid_host(h):
            raise _fail(f"host name {h!r:.40} is not allowed: use 1 to 32 of A-Z a-z 0-9 _ . -", "--hosts")
    if len(set(hosts)) != len(hosts):
        raise _fail(f"host names repeat: {', '.join(sorted({h for h in hosts if list(hosts).count(h) > 1}))}",
                    "--hosts")


def tls_endpoint(endpoint: str) -> str:
    """The TLS form of a Zenoh endpoint: ``tcp/1.2.3.4:7447`` → ``tls/1.2.3.4:7447``; a ``tls/``
    endpoint is returned as it is; any other protocol (or no address) is a ValueError."""
    if not isinstance(endpoint, str):
        raise ValueError(f"not an endpoint: {endpoint!r:.80}")
    proto, sep, address = endpoint.partition("/")
    if not sep or not address or proto not in ("tcp", "tls"):
        raise ValueError(f"secure mode needs a tcp/ or tls/ endpoint (tls/HOST:PORT), got {endpoint!r:.80}")
    return f"tls/{address}"


# -- certificates --------------------------------------------------------------------------------------------------


def _new_key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "antiflock"),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _san(addresses: Sequence[str]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for a in addresses:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(a)))
        except ValueError:
            names.append(x509.DNSName(a))
    return x509.SubjectAlternativeName(names)


def _make_ca(key: ec.EllipticCurvePrivateKey, now: datetime, days: int) -> x509.Certificate:
    name = _name("antiflock CA")
    return (x509.CertificateBuilder()
            .subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - CLOCK_SKEW).not_valid_after(now + timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                         crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))


def _make_leaf(identity: str, key: ec.EllipticCurvePrivateKey, ca: x509.Certificate,
               ca_key: ec.EllipticCurvePrivateKey, not_before: datetime, not_after: datetime,
               sans: Sequence[str]) -> x509.Certificate:
    """A leaf certificate for ``identity`` (its CN), usable as TLS server and client."""
    return (x509.CertificateBuilder()
            .subject_name(_name(identity)).issuer_name(ca.subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(not_before).not_valid_after(not_after)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(_san(sans), critical=False)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _cert_pem(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def _write_atomic(path: Path, data: bytes, mode: int) -> None:
    """``data`` into ``path`` through a temporary file in the same directory, created with ``mode``
    (never wider, not even for an instant), flushed to disk, then renamed over ``path``."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _check_addresses(addresses: Sequence[str]) -> None:
    if isinstance(addresses, str) or not addresses:
        raise _fail("give at least one router address (a DNS name or an IP address)", "--router-address")
    for a in addresses:
        if not isinstance(a, str):
            raise _fail(f"not a DNS name or an IP address: {a!r:.60}", "--router-address")
        try:
            ipaddress.ip_address(a)
        except ValueError:
            if not _DNS.match(a):
                raise _fail(f"not a DNS name or an IP address: {a!r:.60}", "--router-address") from None


def _ours(name: str) -> bool:
    """``name`` is one that :func:`init` writes (a key, a certificate, the ACL, the manifest)."""
    own = r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}\.(key|pem)"
    return (name in (ACL_FILE, MANIFEST) or bool(re.fullmatch(own, name))
            or bool(re.fullmatch(rf"\.({own}|{re.escape(ACL_FILE)}|{re.escape(MANIFEST)})\.[A-Za-z0-9_]+\.tmp", name)))


def init(path: str | Path, *, uavs: int, hosts: Sequence[str] = (), monitors: int = 1,
         router_addresses: Sequence[str] = ("localhost", "127.0.0.1"), days: int = 365, ca_days: int = 3650,
         force: bool = False) -> SecureDir:
    """Create a secure directory at ``path``: a new CA, a certificate and key for every identity,
    the router's ACL and the manifest. Refuses a directory that already holds a CA (``ca.pem``)
    unless ``force``: its certificates would no longer be accepted by a router using the new one."""
    _check_counts(uavs, hosts, monitors)
    hosts, addresses = tuple(hosts), tuple(router_addresses)
    _check_addresses(addresses)
    for field, value in (("--days", days), ("--ca-days", ca_days)):
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 100 * 366:
            raise _fail(f"must be a whole number of days from 1 to 36600, got {value!r:.40}", field)
    if days > ca_days:
        raise _fail(f"leaf certificates ({days} days) cannot outlive the CA ({ca_days} days)", "--days")
    root = Path(path).absolute()
    if root.exists() and not root.is_dir():
        raise _fail(f"{root} exists and is not a directory")
    if not str(path).strip():
        raise _fail("no directory given", "DIR")
    if (root / f"{CA}.pem").exists():
        if not force:
            raise _fail(f"{root} already holds a CA ({root / 'ca.pem'}): choose another directory, or replace every "
                        f"certificate in it with --force")
    elif root.is_dir() and (theirs := [p.name for p in root.iterdir() if not _ours(p.name)]):
        # it is made private (0700) and filled with keys: not somebody else's directory (what an
        # interrupted init left, its keys without the CA, is taken again)
        raise _fail(f"{root} holds files secure init does not write ({theirs[0]!r:.40}…) and no CA: choose a new "
                    f"or empty directory", "DIR")
    try:
        root.mkdir(mode=0o700, parents=True, exist_ok=True)
        os.chmod(root, 0o700)
        for p in root.glob(".*.tmp"):  # what a killed init was writing: part of a key, perhaps
            if _ours(p.name):
                p.unlink()
    except OSError as exc:
        raise _fail(f"cannot create {root}: {exc.strerror or exc}") from None

    now = datetime.now(UTC).replace(microsecond=0)
    not_before, not_after = now - CLOCK_SKEW, now + timedelta(days=days)
    ca_key = _new_key()
    ca = _make_ca(ca_key, now, ca_days)
    try:
        _write_atomic(root / f"{CA}.key", _key_pem(ca_key), 0o600)
        for identity in _identities(uavs, hosts, monitors):
            key = _new_key()
            sans = addresses if identity == ROUTER else (identity,)
            cert = _make_leaf(identity, key, ca, ca_key, not_before, not_after, sans)
            _write_atomic(root / f"{identity}.key", _key_pem(key), 0o600)
            _write_atomic(root / f"{identity}.pem", _cert_pem(cert), 0o644)
        acl = json.dumps(acl_config(uavs, hosts, monitors), indent=1) + "\n"
        _write_atomic(root / ACL_FILE, acl.encode(), 0o644)
        # the CA certificate and then the manifest last: a directory holding both is complete
        _write_atomic(root / f"{CA}.pem", _cert_pem(ca), 0o644)
        manifest = {"uavs": uavs, "hosts": list(hosts), "monitors": monitors, "router_addresses": list(addresses),
                    "created": _iso(now), "expires": _iso(not_after), "version": MANIFEST_VERSION}
        _write_atomic(root / MANIFEST, (json.dumps(manifest, indent=2) + "\n").encode(), 0o644)
    except OSError as exc:
        raise _fail(f"cannot write into {root}: {exc.strerror or exc}") from None
    return SecureDir(root, uavs, hosts, monitors, addresses)


# -- reading and checking ------------------------------------------------------------------------------------------


MAX_FILE = 1024 * 1024  # a manifest, a certificate or a key: a few KiB each


def _read(path: Path, what: str) -> bytes:
    from sim_world.recording import read_regular

    try:
        data = read_regular(path, MAX_FILE)  # a FIFO or a device is refused, not waited on
    except FileNotFoundError:
        raise _fail(f"{path}: {what} is missing") from None
    except OSError as exc:
        raise _fail(f"{path}: {what} is unreadable: {exc.strerror or exc}") from None
    if len(data) > MAX_FILE:
        raise _fail(f"{path}: {what} is larger than {MAX_FILE} bytes")
    return data


def _load_cert(path: Path, what: str = "certificate") -> x509.Certificate:
    data = _read(path, what)
    try:
        return x509.load_pem_x509_certificate(data)
    except (ValueError, UnsupportedAlgorithm):
        raise _fail(f"{path}: not a PEM certificate") from None


def _load_key(path: Path) -> ec.EllipticCurvePrivateKey:
    data = _read(path, "private key")
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except TypeError:
        raise _fail(f"{path}: private key is encrypted; secure mode needs it unencrypted (PKCS#8 PEM)") from None
    except (ValueError, UnsupportedAlgorithm):
        raise _fail(f"{path}: not a PEM private key") from None
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise _fail(f"{path}: private key is not an EC key")
    return key


def _cn(cert: x509.Certificate) -> str | None:
    attrs = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    value = attrs[0].value if attrs else None
    return value if isinstance(value, str) else None


def _check_times(path: Path, cert: x509.Certificate, now: datetime) -> None:
    if now > cert.not_valid_after_utc:
        raise _fail(f"{path}: certificate expired on {_iso(cert.not_valid_after_utc)} (now {_iso(now)}): "
                    f"create new certificates with 'antiflock secure init --force'")
    if now < cert.not_valid_before_utc:
        raise _fail(f"{path}: certificate not yet valid: valid from {_iso(cert.not_valid_before_utc)} "
                    f"(now {_iso(now)}; is this machine's clock right?)")


def _same_public_key(a: ec.EllipticCurvePublicKey, b: object) -> bool:
    if not isinstance(b, ec.EllipticCurvePublicKey):
        return False
    fmt = (serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)
    return a.public_bytes(*fmt) == b.public_bytes(*fmt)


@dataclass(frozen=True)
class SecureDir:
    """A secure directory made by :func:`init`, as its manifest describes it."""

    path: Path
    uavs: int
    hosts: tuple[str, ...]
    monitors: int
    router_addresses: tuple[str, ...]

    @classmethod
    def load(cls, path: str | Path) -> SecureDir:
        """The secure directory at ``path``, from its manifest; a SecurityError if the directory
        or its manifest is missing or malformed (certificates are checked by :meth:`check_identity`)."""
        root = Path(path).absolute()
        if not root.is_dir():
            raise _fail(f"{root}: no such secure directory (create one with 'antiflock secure init {path} --uavs N')")
        manifest = root / MANIFEST
        raw = _read(manifest, "manifest")
        try:
            data = json.loads(raw)
        except (ValueError, UnicodeDecodeError, RecursionError) as exc:
            raise _fail(f"{manifest}: manifest is not valid JSON: {str(exc)[:120]}") from None
        if not isinstance(data, dict):
            raise _fail(f"{manifest}: manifest is malformed: not a JSON object")
        if data.get("version") != MANIFEST_VERSION:
            raise _fail(f"{manifest}: manifest version {data.get('version')!r:.20} is not {MANIFEST_VERSION}")
        uavs, hosts, monitors, addresses = (data.get(f) for f in ("uavs", "hosts", "monitors", "router_addresses"))
        if not isinstance(uavs, int) or not isinstance(monitors, int):
            raise _fail(f"{manifest}: manifest is malformed: 'uavs' and 'monitors' must be whole numbers")
        if not (isinstance(hosts, list) and all(isinstance(h, str) for h in hosts)):
            raise _fail(f"{manifest}: manifest is malformed: 'hosts' must be a list of names")
        if not (isinstance(addresses, list) and addresses and all(isinstance(a, str) for a in addresses)):
            raise _fail(f"{manifest}: manifest is malformed: 'router_addresses' must be a list of addresses")
        try:
            _check_counts(uavs, hosts, monitors)
        except SecurityError as exc:
            raise _fail(f"{manifest}: manifest is malformed: {exc.field.lstrip('-')} {exc.reason}") from None
        return cls(root, uavs, tuple(hosts), monitors, tuple(addresses))

    def identities(self) -> list[str]:
        """Every identity of this directory: router, world, agent-<i>, host-<name>, monitor-<j>."""
        return _identities(self.uavs, self.hosts, self.monitors)

    def _describe(self) -> str:
        parts = [ROUTER, WORLD, "agent-0" if self.uavs == 1 else f"agent-0..agent-{self.uavs - 1}"]
        parts += [f"host-{h}" for h in self.hosts]
        if self.monitors:
            parts.append("monitor-0" if self.monitors == 1 else f"monitor-0..monitor-{self.monitors - 1}")
        return ", ".join(parts)

    def _paths(self, identity: str) -> tuple[Path, Path]:
        return self.path / f"{identity}.pem", self.path / f"{identity}.key"

    def files(self, identity: str) -> tuple[Path, Path]:
        """(certificate, private key) of ``identity``, once :meth:`check_identity` accepts them."""
        self.check_identity(identity)
        return self._paths(identity)

    def check_identity(self, identity: str, now: datetime | None = None) -> None:
        """Raise a one-line SecurityError naming the file and the problem unless ``identity`` is one
        of this directory's and its certificate is readable, valid ``now``, signed by this
        directory's CA, made for ``identity`` (CN) and matched by its private key. One signature
        check and two small files: cheap enough for every process start."""
        if not isinstance(identity, str) or identity not in self.identities():
            raise _fail(f"{self.path}: unknown identity {identity!r:.60}; this directory has {self._describe()}")
        moment = _utc(now)
        ca_path = self.path / f"{CA}.pem"
        ca = _load_cert(ca_path, "CA certificate")
        _check_times(ca_path, ca, moment)
        ca_public = ca.public_key()
        if not isinstance(ca_public, ec.EllipticCurvePublicKey):
            raise _fail(f"{ca_path}: the CA certificate's key is not an EC key")
        cert_path, key_path = self._paths(identity)
        cert = _load_cert(cert_path)
        try:
            if cert.issuer != ca.subject or cert.signature_hash_algorithm is None:
                raise InvalidSignature
            ca_public.verify(cert.signature, cert.tbs_certificate_bytes, ec.ECDSA(cert.signature_hash_algorithm))
        except (InvalidSignature, UnsupportedAlgorithm, ValueError, TypeError):
            raise _fail(f"{cert_path}: certificate is not signed by this directory's CA ({ca_path})") from None
        cn = _cn(cert)
        if cn != identity:
            raise _fail(f"{cert_path}: certificate is made for {cn!r:.60} (its CN), not for {identity!r} as expected")
        _check_times(cert_path, cert, moment)
        key = _load_key(key_path)
        if not _same_public_key(key.public_key(), cert.public_key()):
            raise _fail(f"{key_path}: private key does not match the certificate {cert_path}")

    def client_config(self, identity: str) -> list[tuple[str, str]]:
        """Zenoh config overrides (key, JSON5 value) for a client with mutual TLS as ``identity``;
        apply each with ``zenoh.Config.insert_json5`` and connect to a ``tls/`` endpoint."""
        cert, key = self.files(identity)
        return [(f"{_TLS}/root_ca_certificate", json.dumps(str(self.path / f"{CA}.pem"))),
                (f"{_TLS}/connect_private_key", json.dumps(str(key))),
                (f"{_TLS}/connect_certificate", json.dumps(str(cert))),
                (f"{_TLS}/enable_mtls", "true")]

    def router_config(self) -> list[tuple[str, str]]:
        """Zenoh config overrides for the router: listen with mutual TLS as ``router``, connect to
        other routers as ``router`` too, and enforce this directory's ACL."""
        cert, key = self.files(ROUTER)
        return [(f"{_TLS}/root_ca_certificate", json.dumps(str(self.path / f"{CA}.pem"))),
                (f"{_TLS}/listen_private_key", json.dumps(str(key))),
                (f"{_TLS}/listen_certificate", json.dumps(str(cert))),
                (f"{_TLS}/enable_mtls", "true"),
                (f"{_TLS}/connect_private_key", json.dumps(str(key))),
                (f"{_TLS}/connect_certificate", json.dumps(str(cert))),
                ("access_control", json.dumps(acl_config(self.uavs, self.hosts, self.monitors)))]

