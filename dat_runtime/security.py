"""A secured deployment: a CA, one certificate per process, Zenoh configs with mTLS and an ACL.

``dat-runtime security init --agents N --out DIR`` (:func:`init`) writes into ``DIR``::

    ca.pem  ca-key.pem                          the run's own certificate authority
    router.pem  router-key.pem  router.json5    the router: listens on tls/ only, mTLS, the ACL
    monitor.pem monitor-key.pem monitor.json5   the monitor: a client of the router
    agent-<i>.pem agent-<i>-key.pem agent-<i>.json5   agent i, a client of the router

Every process is a Zenoh **client** of one router: all traffic passes it, and the router's
``access_control`` (default deny) is where the policy is enforced.  Subjects are matched by the
common name of the certificate the remote presented in the mTLS handshake (``agent-<i>``,
``monitor``), so a certificate is an identity.  Under the policy (keys from
:mod:`dat_runtime.transport.keys`, for any run name unless ``run`` is given):

- agent i may publish only ``dat/<run>/agent/<i>/predicted`` and ``.../telemetry`` and declare
  only the liveliness token ``dat/<run>/alive/<i>``; it may subscribe to every agent's
  predictions (its neighbours') and the liveliness tokens, and is delivered exactly those;
- the monitor may only subscribe to telemetry and liveliness, and publishes nothing;
- a certificate from this CA with any other common name may do nothing; a client without a
  certificate of this CA cannot open a link at all (the TLS handshake fails).

Private keys are written with mode 0600 (from creation on).  ``ca-key.pem`` is needed only to
issue certificates; no process reads it, and it belongs offline.  The configs name the
certificate files by absolute path: move the directory and run ``init`` again (or edit them).
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from dat_runtime.errors import ConfigError
from dat_runtime.transport import keys

__all__ = [
    "Layout",
    "init",
    "router_policy",
    "agent_name",
]

ROUTER, MONITOR, CA = "router", "monitor", "ca"
_DEFAULT_ROUTER = "tls/127.0.0.1:7447"
_ALWAYS_SANS = ("localhost", "127.0.0.1", "::1")
_DNS_NAME = re.compile(
    r"^(\*\.)?([A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?\.)*"
    r"[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?$"
)


def agent_name(i: int) -> str:
    """The certificate common name, ACL subject and file stem of agent ``i``."""
    return f"agent-{i}"


@dataclass(frozen=True)
class Layout:
    """Where :func:`init` puts each file in ``root``."""

    root: Path

    def cert(self, name: str) -> Path:
        return self.root / f"{name}.pem"

    def key(self, name: str) -> Path:
        return self.root / f"{name}-key.pem"

    def config(self, name: str) -> Path:
        return self.root / f"{name}.json5"

    def agent_config(self, i: int) -> Path:
        return self.config(agent_name(i))

    def monitor_config(self) -> Path:
        return self.config(MONITOR)

    def router_config(self) -> Path:
        return self.config(ROUTER)

    def check(self, n_agents: int) -> None:
        """Raise ConfigError unless the configs of the monitor and agents 0..N-1 are here."""
        missing = [
            p
            for p in [self.monitor_config()] + [self.agent_config(i) for i in range(n_agents)]
            if not p.is_file()
        ]
        if missing:
            raise ConfigError(
                f"security dir {self.root}: missing {', '.join(p.name for p in missing[:3])}"
                f"{' …' if len(missing) > 3 else ''} (made by `dat-runtime security init "
                f"--agents {n_agents}`?)"
            )


# -- certificates ---------------------------------------------------------------------------------


def _san(host: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        pass
    if not _DNS_NAME.match(host) or len(host) > 253:
        raise ConfigError(f"--hosts {host!r}: not an IP address or a DNS name")
    return x509.DNSName(host)


def _endpoint_host(endpoint: str) -> str:
    """``tls/HOST:PORT`` -> HOST (brackets of an IPv6 address removed)."""
    proto, sep, rest = endpoint.partition("/")
    rest = rest.split("#")[0].split("?")[0]
    host, colon, port = rest.rpartition(":")
    if proto != "tls" or not sep or not colon or not port.isdigit() or not host:
        raise ConfigError(f"router endpoint {endpoint!r}: expected tls/HOST:PORT")
    return host.strip("[]")


def _write_private(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` readable by its owner only (0600 from the moment it exists)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)  # an existing file keeps its mode through O_CREAT
        os.write(fd, data)
    finally:
        os.close(fd)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def _usage(*, ca: bool) -> x509.KeyUsage:
    return x509.KeyUsage(
        digital_signature=True,
        content_commitment=False,
        key_encipherment=False,
        data_encipherment=False,
        key_agreement=False,
        key_cert_sign=ca,
        crl_sign=ca,
        encipher_only=False,
        decipher_only=False,
    )


def _make_ca(
    common_name: str, now: dt.datetime, days: int
) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))  # tolerate small clock skew
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(_usage(ca=True), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return cert, key


def _make_leaf(
    common_name: str,
    sans: Sequence[str],
    ca_cert: x509.Certificate,
    ca_key: ec.EllipticCurvePrivateKey,
    now: dt.datetime,
    days: int,
) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(_usage(ca=False), critical=True)
        .add_extension(
            # one certificate serves both ends of a link: the router is a TLS server, the
            # agents are TLS clients (and would be servers if they listened)
            x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
            ),
            critical=False,
        )
        .add_extension(x509.SubjectAlternativeName([_san(h) for h in sans]), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False
        )
        .sign(ca_key, hashes.SHA256())
    )
    return cert, key


# -- Zenoh configs --------------------------------------------------------------------------------


def _tls(layout: Layout, name: str, side: str) -> dict[str, Any]:
    return {
        "root_ca_certificate": str(layout.cert(CA)),
        f"{side}_certificate": str(layout.cert(name)),
        f"{side}_private_key": str(layout.key(name)),
        # without it a client silently sends no certificate (docs/runtime.md, "Platform facts")
        "enable_mtls": True,
        "verify_name_on_connect": True,
        "close_link_on_expiration": True,
    }


def _client_config(layout: Layout, name: str, router: Sequence[str]) -> dict[str, Any]:
    return {
        "mode": "client",
        "connect": {"endpoints": list(router)},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"protocols": ["tls"], "tls": _tls(layout, name, "connect")}},
    }


def router_policy(n_agents: int, run: str = "*") -> dict[str, Any]:
    """The router's ``access_control`` section (see the module docstring).

    ``run``: the one run name the policy is for; ``*`` (default) means any run.
    """
    if run != "*":
        keys.validate_run(run)
    base = f"{keys.ROOT}/{run}"
    every_predicted = f"{base}/agent/*/predicted"
    every_telemetry = f"{base}/agent/*/telemetry"
    # zenoh-ext's advanced publisher and subscriber (the telemetry cache a restarted monitor
    # recovers from) talk under <key>/@adv/...: heartbeats, detection tokens, cache queries
    every_telemetry_adv = f"{every_telemetry}/@adv/**"
    alive = f"{base}/alive/*"
    monitor_alive = f"{base}/monitor/alive"
    every_ack = f"{base}/agent/*/ack"
    every_message = [
        "put",
        "delete",
        "declare_subscriber",
        "query",
        "declare_queryable",
        "reply",
        "liveliness_token",
        "declare_liveliness_subscriber",
        "liveliness_query",
    ]

    def rule(rid: str, flows: list[str], messages: list[str], key_exprs: list[str]) -> dict:
        return {
            "id": rid,
            "permission": "allow",
            "flows": flows,
            "messages": messages,
            "key_exprs": key_exprs,
        }

    rules = [
        # Ingress: what a client may send into the router.  Egress: what the router may send to
        # it.  A client's own publications only ever need ingress.
        rule("agent-subscribe", ["ingress"], ["declare_subscriber"], [every_predicted]),
        rule("agent-deliver", ["egress"], ["put"], [every_predicted]),
        # a publisher learns of matching subscribers through their declarations, routed to it
        rule(
            "agent-see-subscribers",
            ["egress"],
            ["declare_subscriber"],
            [every_predicted, every_telemetry],
        ),
        rule("monitor-subscribe", ["ingress"], ["declare_subscriber"], [every_telemetry]),
        rule("monitor-deliver", ["egress"], ["put"], [every_telemetry]),
        # a liveliness subscriber's history arrives as token declarations: no query or reply
        # needs allowing (checked on 1.10)
        rule(
            "liveliness-watch",
            ["ingress"],
            ["declare_liveliness_subscriber"],
            [alive],
        ),
        rule("liveliness-deliver", ["egress"], ["liveliness_token"], [alive]),
        # the monitor's receipts (ack) and its token, which agents wait for before step 0
        rule("monitor-ack", ["ingress"], ["put"], [every_ack]),
        rule("monitor-token", ["ingress"], ["liveliness_token"], [monitor_alive]),
        rule(
            "monitor-watch",
            ["ingress", "egress"],
            ["declare_liveliness_subscriber", "liveliness_token", "liveliness_query", "reply"],
            [monitor_alive],
        ),
        # the advanced subscriber: every kind of message on the telemetry's @adv side, both ways,
        # and the cached telemetry itself coming back as replies
        rule("monitor-recover", ["ingress", "egress"], every_message, [every_telemetry_adv]),
        rule("monitor-recovered", ["ingress", "egress"], ["query", "reply"], [every_telemetry]),
        rule("agent-see-recovery", ["egress"], every_message, [every_telemetry_adv]),
        # agents ask each other's 'latest' queryables (rejoin, resynchronisation after an outage)
        rule("agent-ask-latest", ["ingress"], ["query"], [f"{base}/agent/*/latest"]),
        rule("agent-latest-answers", ["egress"], ["reply"], [f"{base}/agent/*/latest"]),
    ]
    subjects = [{"id": MONITOR, "cert_common_names": [MONITOR]}]
    policies = [
        {
            "id": MONITOR,
            "rules": [
                "monitor-subscribe",
                "monitor-deliver",
                "liveliness-watch",
                "liveliness-deliver",
                "monitor-ack",
                "monitor-token",
                "monitor-watch",
                "monitor-recover",
                "monitor-recovered",
            ],
            "subjects": [MONITOR],
        }
    ]
    shared = [
        "agent-subscribe",
        "agent-deliver",
        "agent-see-subscribers",
        "liveliness-watch",
        "liveliness-deliver",
        "monitor-watch",
        "agent-see-recovery",
        "agent-ask-latest",
        "agent-latest-answers",
    ]
    for i in range(n_agents):
        name = agent_name(i)
        own = f"{base}/agent/{i}"
        rules.append(
            rule(f"{name}-publish", ["ingress"], ["put"], [f"{own}/predicted", f"{own}/telemetry"])
        )
        rules.append(
            rule(f"{name}-token", ["ingress"], ["liveliness_token"], [f"{base}/alive/{i}"])
        )
        # its telemetry cache (heartbeats, detection token, the queryable and its replies) and
        # the monitor's receipts for it
        own_adv = f"{own}/telemetry/@adv/**"
        rules.append(rule(f"{name}-cache", ["ingress"], every_message, [own_adv]))
        rules.append(rule(f"{name}-cached", ["ingress"], ["reply"], [f"{own}/telemetry"]))
        rules.append(rule(f"{name}-ack", ["ingress"], ["declare_subscriber"], [f"{own}/ack"]))
        rules.append(rule(f"{name}-ack-deliver", ["egress"], ["put"], [f"{own}/ack"]))
        # its 'latest' queryable, which a rejoining or resynchronising neighbour asks
        rules.append(
            rule(f"{name}-latest", ["ingress"], ["declare_queryable", "reply"], [f"{own}/latest"])
        )
        rules.append(rule(f"{name}-latest-asked", ["egress"], ["query"], [f"{own}/latest"]))
        own_rules = [f"{name}-{r}" for r in ("publish", "token", "cache", "cached", "ack",
                                             "ack-deliver", "latest", "latest-asked")]  # fmt: skip
        subjects.append({"id": name, "cert_common_names": [name]})
        policies.append({"id": name, "rules": [*own_rules, *shared], "subjects": [name]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def _router_config(
    layout: Layout, listen: Sequence[str], n_agents: int, run: str
) -> dict[str, Any]:
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"protocols": ["tls"], "tls": _tls(layout, ROUTER, "listen")}},
        "access_control": router_policy(n_agents, run),
    }


def _write_config(path: Path, body: dict[str, Any], what: str) -> None:
    head = f"// {what}; written by `dat-runtime security init`. JSON5 (plain JSON here).\n"
    path.write_text(head + json.dumps(body, indent=2) + "\n")


# -- the command ----------------------------------------------------------------------------------


def init(
    out: Path,
    n_agents: int,
    *,
    hosts: Sequence[str] = (),
    router: Sequence[str] = (),
    router_listen: Sequence[str] = (),
    run: str = "*",
    days: int = 365,
    overwrite: bool = False,
) -> list[Path]:
    """Write the CA, certificates, keys and configs of a secured deployment; returns the paths.

    - ``hosts``: further names or IP addresses put in every certificate's subject alternative
      names (``localhost``, ``127.0.0.1`` and ``::1`` always are; so are the ``router`` hosts).
    - ``router``: the endpoints (``tls/HOST:PORT``) the monitor and agents connect to; default
      ``tls/127.0.0.1:7447``.  ``router_listen``: where the router listens (default: ``router``).
    - ``run``: restrict the policy to this run name (``*``: any run).
    - ``days``: validity of the certificates (the CA's: at least ten years).
    """
    if isinstance(n_agents, bool) or not isinstance(n_agents, int) or n_agents < 1:
        raise ConfigError(f"--agents {n_agents!r}: must be a positive integer")
    if not 1 <= days <= 3650:
        raise ConfigError(f"--days {days}: must be in [1, 3650]")
    router = tuple(router) or (_DEFAULT_ROUTER,)
    router_listen = tuple(router_listen) or router
    router_hosts = [_endpoint_host(ep) for ep in router]
    for ep in router_listen:
        _endpoint_host(ep)
    router_policy(n_agents, run)  # validates run
    sans = list(dict.fromkeys([*_ALWAYS_SANS, *hosts]))
    for h in sans:
        _san(h)  # refuse a bad host before anything is written
    router_sans = list(
        dict.fromkeys([*sans, *(h for h in router_hosts if h not in ("0.0.0.0", "::"))])
    )
    out = Path(out).resolve()
    layout = Layout(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a directory")
    if layout.cert(CA).exists() and not overwrite:
        raise ConfigError(f"--out {out}: already holds a CA (ca.pem); pass --overwrite to replace")
    try:
        out.mkdir(parents=True, exist_ok=True, mode=0o700)
    except OSError as err:
        raise ConfigError(f"--out {out}: cannot write there: {err.strerror}") from None

    now = dt.datetime.now(dt.UTC)
    ca_cert, ca_key = _make_ca("dat-runtime CA", now, max(3650, days))
    written: list[Path] = []

    def save(name: str, cert: x509.Certificate, key: ec.EllipticCurvePrivateKey) -> None:
        layout.cert(name).write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        _write_private(layout.key(name), _key_pem(key))
        written.extend([layout.cert(name), layout.key(name)])

    save(CA, ca_cert, ca_key)
    save(ROUTER, *_make_leaf(ROUTER, router_sans, ca_cert, ca_key, now, days))
    _write_config(
        layout.router_config(),
        _router_config(layout, router_listen, n_agents, run),
        "the router (mTLS, access control)",
    )
    written.append(layout.router_config())
    for name in [MONITOR] + [agent_name(i) for i in range(n_agents)]:
        save(name, *_make_leaf(name, sans, ca_cert, ca_key, now, days))
        _write_config(
            layout.config(name),
            _client_config(layout, name, router),
            f"{name}, a client of the router (mTLS)",
        )
        written.append(layout.config(name))
    return written
