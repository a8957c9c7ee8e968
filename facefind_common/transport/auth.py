"""Who may say what on the bus: one identity per role, the router's access control, optional mutual TLS.

`facefind secrets init DIR [--tls]` writes, all 0600 in a 0700 folder:

    DIR/<role>.json      {"user": <role>, "password": ...}   one per ROLES entry
    DIR/users.txt        user:password lines, the router's usrpwd dictionary
    DIR/router.json5     a zenohd config (no listen endpoints: the router's --listen decides): usrpwd
                         authentication and `access_control` with default deny (PERMISSIONS below)
    --tls: DIR/ca.pem, ca.key (a private CA), router.pem/key (server certificate for --host names),
           <role>.pem/key (client certificates, common name = the role): mutual TLS on tls/ endpoints;
           DIR/router.json, the routers' own login: a router meshes with routers on other machines
           (`--connect`, docs/multihost.md) as the `router` identity (MESH below)

Services find DIR through FACEFIND_SECRETS (Compose and `facefind up` set it); `client_settings(role)`
turns it into the Zenoh config entries a session needs. Without FACEFIND_SECRETS nothing is added (no auth),
and a router that requires auth refuses such a session at connect.

The router enforces PERMISSIONS; zenoh 1.x checks each message where it enters the router from the sender's
link (ingress) and where it leaves towards a receiver's link (egress), so a grant is a set of ingress and
egress rules (`_rules`). Checked against zenoh 1.10.2 by tests/test_auth.py.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import sys
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from facefind_common.transport import keys

ENV = "FACEFIND_SECRETS"
ROLES = ("learner", "actor", "bridge", "evaluator", "recorder", "operator", "viewer")
DEFAULT_HOSTS = ("localhost", "127.0.0.1", "router")  # the router certificate's names (Compose: "router")

# Key expressions (any rig), from the one key space (keys.py). "$*" matches within a chunk: "actor$*" is
# actor, actor-0, actor-sim...
TRANSITIONS, EPISODES = keys.any_rig(keys.TRANSITIONS), keys.any_rig(keys.EPISODES)
WEIGHTS, WEIGHTS_LATEST = keys.any_rig(keys.WEIGHTS), keys.any_rig(keys.WEIGHTS, keys.LATEST)
STATS, EVAL, ALIVE = keys.any_rig(keys.STATS), keys.any_rig(keys.EVAL), keys.any_rig(keys.ALIVE)
CONTROL = (keys.any_rig(keys.CONTROL), keys.any_rig(keys.CONTROL, "*"))
FIND = keys.any_rig(keys.BRIDGE, keys.FIND)
EVERYTHING = keys.everything()

# Meshed routers (TLS only). A router that connects to another is a client of its auth and access control,
# and zenoh 1.10.2 checks that link on both ends: the accepting router sees the connecting one's login and
# client certificate, the connecting router only the accepting one's server certificate. So every router
# logs in as MESH (DIR/router.json), shows router.pem (issued for server and client use) as its client
# certificate, and each end matches the link by the certificate's common name MESH: one subject, allowed
# every message both ways. Roles are checked where they enter the mesh, by their own router; what crosses
# a router link was checked there. Without TLS the connecting end cannot tell its peer router from anyone
# (a usrpwd login goes one way only), so there is no mesh without --tls.
MESH = "router"
MESH_MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
                 "declare_liveliness_subscriber", "liveliness_query")


@dataclass(frozen=True)
class Grant:
    """What one role may do. `own` is the component-id pattern of its stats, liveliness and experience keys."""

    own: str | None
    publish: tuple[str, ...] = ()  # put
    subscribe: tuple[str, ...] = ()  # declare_subscriber, receive puts
    query: tuple[str, ...] = ()  # get, receive replies
    answer: tuple[str, ...] = ()  # declare_queryable, receive queries, reply


def _own(prefix: str, own: str) -> str:
    return f"{prefix}/{own}"


PERMISSIONS: dict[str, Grant] = {
    "learner": Grant("learner", publish=(WEIGHTS, _own(STATS, "learner")), answer=(WEIGHTS_LATEST,),
                     subscribe=(f"{TRANSITIONS}/*", f"{EPISODES}/*", *CONTROL)),
    "actor": Grant("actor$*", publish=(_own(TRANSITIONS, "actor$*"), _own(EPISODES, "actor$*"),
                                       _own(STATS, "actor$*")),
                   subscribe=(WEIGHTS, f"{STATS}/*", *CONTROL), query=(WEIGHTS_LATEST,)),
    "bridge": Grant("bridge$*", publish=(_own(TRANSITIONS, "bridge$*"), _own(EPISODES, "bridge$*"),
                                         _own(STATS, "bridge$*")),
                    subscribe=(WEIGHTS, f"{STATS}/*", *CONTROL), query=(WEIGHTS_LATEST,), answer=(FIND,)),
    "evaluator": Grant("evaluator$*", publish=(EVAL, _own(STATS, "evaluator$*")),
                       subscribe=(WEIGHTS, f"{STATS}/*", *CONTROL), query=(WEIGHTS_LATEST,)),
    "recorder": Grant("recorder$*", publish=(_own(STATS, "recorder$*"),), subscribe=(EVERYTHING,)),
    # The operator (`facefind up`'s status board, alive, status, tools) steers: control and the bridge's find;
    # it reads everything (reading is not what the access control protects, see docs/security.md).
    "operator": Grant(None, publish=CONTROL, query=(FIND, WEIGHTS_LATEST), subscribe=(EVERYTHING,)),
    # The live view: reads what it shows and asks for the newest weights; it publishes nothing, so a browser
    # tab (or whoever holds its password) can watch but never stop, steer or teach anything.
    "viewer": Grant(None, subscribe=(f"{TRANSITIONS}/*", f"{EPISODES}/*", f"{STATS}/*", EVAL, WEIGHTS),
                    query=(WEIGHTS_LATEST,)),
}


def _rules(role: str, grant: Grant) -> list[dict[str, Any]]:
    """zenoh access_control rules for one role. A put is checked on ingress from its publisher and on egress
    to each subscriber; a query on ingress from the querier and egress to the queryable, its reply the other
    way round. Declarations are checked going in; going out, every role sees every subscriber and queryable
    declaration: a zenoh 1.x client sends a put or query only where it knows of a matching declaration (and
    a rule's key must include the declared key expression, e.g. the recorder's facefind/**), so hiding them
    would silently mute the publishers, and a rogue's messages must reach the router to be refused there.
    Liveliness: everyone may hold its own token and watch everyone's (presence is not a secret)."""
    def rule(name: str, messages: list[str], flow: str, keys: Iterable[str]) -> dict[str, Any]:
        return {"id": f"{role}-{name}", "permission": "allow", "messages": messages, "flows": [flow],
                "key_exprs": list(keys)}

    out = [rule("declarations", ["declare_subscriber", "declare_queryable"], "egress", [EVERYTHING])]
    if grant.publish:
        out.append(rule("publish", ["put"], "ingress", grant.publish))
    if grant.subscribe:
        out += [rule("subscribe", ["declare_subscriber"], "ingress", grant.subscribe),
                rule("subscribe-receive", ["put"], "egress", grant.subscribe)]
    if grant.query:
        out += [rule("query", ["query"], "ingress", grant.query),
                rule("query-receive", ["reply"], "egress", grant.query)]
    if grant.answer:
        out += [rule("answer", ["declare_queryable", "reply"], "ingress", grant.answer),
                rule("answer-receive", ["query"], "egress", grant.answer)]
    if grant.own is not None:
        out.append(rule("alive", ["liveliness_token"], "ingress", [_own(ALIVE, grant.own)]))
    out += [rule("watch", ["declare_liveliness_subscriber", "liveliness_query"], "ingress", [EVERYTHING]),
            rule("watch-receive", ["liveliness_token", "reply"], "egress", [f"{ALIVE}/*"])]
    return out


def access_control(tls: bool = False) -> dict[str, Any]:
    """The router's access_control section: default deny, one subject per role (username; with TLS also the
    client certificate's common name, so a stolen password is useless without its certificate)."""
    rules, subjects, policies = [], [], []
    for role in ROLES:
        own_rules = _rules(role, PERMISSIONS[role])
        rules += own_rules
        subject: dict[str, Any] = {"id": role, "usernames": [role]}
        if tls:
            subject["cert_common_names"] = [role]
        subjects.append(subject)
        policies.append({"id": role, "subjects": [role], "rules": [r["id"] for r in own_rules]})
    if tls:
        rules.append({"id": f"{MESH}-all", "permission": "allow", "messages": list(MESH_MESSAGES),
                      "flows": ["ingress", "egress"], "key_exprs": [EVERYTHING]})
        subjects.append({"id": MESH, "cert_common_names": [MESH]})
        policies.append({"id": MESH, "subjects": [MESH], "rules": [f"{MESH}-all"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def router_config(folder: Path, tls: bool = False) -> dict[str, Any]:
    """A zenohd config: mode router, usrpwd against DIR/users.txt, access control; with TLS the router's
    certificate and mutual TLS (clients must show a certificate of the private CA). Listen endpoints are
    left to the router's --listen flag."""
    folder = Path(folder).resolve()
    config: dict[str, Any] = {
        "mode": "router",
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"dictionary_file": str(folder / "users.txt")}}},
        "access_control": access_control(tls),
    }
    if tls:
        config["transport"]["link"] = {"tls": {
            "root_ca_certificate": str(folder / "ca.pem"), "listen_certificate": str(folder / "router.pem"),
            "listen_private_key": str(folder / "router.key"), "enable_mtls": True,
            # --connect to a peer router: the same certificate as its client certificate, and its login
            "connect_certificate": str(folder / "router.pem"), "connect_private_key": str(folder / "router.key")}}
        mesh = _credentials(folder, MESH)
        config["transport"]["auth"]["usrpwd"].update({"user": mesh["user"], "password": mesh["password"]})
    return config


# ---------------------------------------------------------------------------------------------------------
# Secrets folder


class SecretsError(RuntimeError):
    """A secrets folder that cannot be used (missing role file, unreadable JSON)."""


class SecretsEnvError(SystemExit):
    """$FACEFIND_SECRETS names no usable secrets folder: the deployment's mistake, not a bug. Raised where a
    session is about to open (start-up), after one line on stderr; a SystemExit with status 2 (a bad
    setting, like a bad argument), so every command and service ends with that line, not a traceback."""

    def __init__(self, message: str):
        print(f"error: {message}", file=sys.stderr, flush=True)
        super().__init__(2)
        self.message = message


def _write_private(path: Path, data: bytes | str) -> None:
    """Writes `path` with mode 0600 from the start (never briefly world-readable)."""
    data = data.encode() if isinstance(data, str) else data
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(tmp, 0o600)
    os.replace(tmp, path)


_DNS_LABEL = re.compile(r"(?!-)[A-Za-z0-9-]{1,63}(?<!-)")


def host_name(text: str) -> str:
    """`text` if it is an IP address or a DNS name (RFC 1123 labels, 253 characters at most), for the router
    certificate; ValueError otherwise (an empty name, spaces, a URL...)."""
    import ipaddress

    try:
        return str(ipaddress.ip_address(text))
    except ValueError:
        pass
    name = text[:-1] if text.endswith(".") else text
    if not name or len(name) > 253 or not all(_DNS_LABEL.fullmatch(label) for label in name.split(".")):
        raise ValueError(f"{text!r} is neither an IP address nor a DNS name (letters, digits, '-' and dots)")
    return name


def init_secrets(folder: str | Path, *, tls: bool = False, force: bool = False,
                 hosts: Iterable[str] = ()) -> list[Path]:
    """Creates (or completes) a secrets folder; returns the files written. Existing credentials and
    certificates are kept unless `force`; users.txt and router.json5 are always rewritten from them.
    `hosts`: extra names (DNS or IP) for the router certificate, beside DEFAULT_HOSTS."""
    try:
        hosts = [host_name(h) for h in hosts]
    except ValueError as e:
        raise SecretsError(f"--host: {e}") from None
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    written: list[Path] = []
    users = []
    for role in (*ROLES, MESH) if tls else ROLES:
        path = folder / f"{role}.json"
        if force or not path.exists():
            _write_private(path, json.dumps({"user": role, "password": secrets.token_urlsafe(24)}) + "\n")
            written.append(path)
        users.append(_credentials(folder, role))
    _write_private(folder / "users.txt", "".join(f"{c['user']}:{c['password']}\n" for c in users))
    if tls:
        written += ensure_certificates(folder, hosts=(*DEFAULT_HOSTS, *hosts), force=force)
    _write_private(folder / "router.json5", json.dumps(router_config(folder, tls), indent=2) + "\n")
    return [*written, folder / "users.txt", folder / "router.json5"]


# ---------------------------------------------------------------------------------------------------------
# TLS: a private CA, a server certificate for the router, one client certificate per role (CN = role).
# With the `cryptography` package (PyPI; an openssl command line is not in the python:slim image).

CERT_DAYS = 3650


def ensure_certificates(folder: Path, hosts: Iterable[str] = DEFAULT_HOSTS, force: bool = False) -> list[Path]:
    """Writes the CA (kept if present and not `force`), router.pem/key and <role>.pem/key for missing ones
    (every one again when the CA is new). Keys: ECDSA P-256, PKCS#8 PEM (what rustls reads)."""
    import datetime
    import ipaddress

    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ImportError:
        raise SecretsError("--tls needs the cryptography package (pip install cryptography)") from None

    def pem_key(key) -> bytes:
        return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                 serialization.NoEncryption())

    now = datetime.datetime.now(datetime.UTC)
    written: list[Path] = []
    ca_pem, ca_key_path = folder / "ca.pem", folder / "ca.key"
    new_ca = force or not (ca_pem.exists() and ca_key_path.exists())
    if new_ca:
        ca_key = ec.generate_private_key(ec.SECP256R1())
        name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "facefind private CA")])
        ca = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(ca_key.public_key())
              .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
              .not_valid_after(now + datetime.timedelta(days=CERT_DAYS))
              .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
              .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                           content_commitment=False, key_encipherment=False,
                                           data_encipherment=False, key_agreement=False, encipher_only=False,
                                           decipher_only=False), critical=True)
              .sign(ca_key, hashes.SHA256()))
        _write_private(ca_key_path, pem_key(ca_key))
        _write_private(ca_pem, ca.public_bytes(serialization.Encoding.PEM))
        written += [ca_pem, ca_key_path]
    else:
        ca = x509.load_pem_x509_certificate(ca_pem.read_bytes())
        ca_key = serialization.load_pem_private_key(ca_key_path.read_bytes(), password=None)

    def canonical(host: str) -> str:
        try:
            return str(ipaddress.ip_address(host))
        except ValueError:
            return host

    def names_of(cert_path: Path) -> set[str]:
        try:
            san = x509.load_pem_x509_certificate(cert_path.read_bytes()).extensions.get_extension_for_class(
                x509.SubjectAlternativeName).value
        except (OSError, ValueError, x509.ExtensionNotFound):
            return set()
        return {str(n) for n in san.get_values_for_type(x509.DNSName) + san.get_values_for_type(x509.IPAddress)}

    def usable_as_client(cert_path: Path) -> bool:
        try:
            usages = x509.load_pem_x509_certificate(cert_path.read_bytes()).extensions.get_extension_for_class(
                x509.ExtendedKeyUsage).value
        except (OSError, ValueError, x509.ExtensionNotFound):
            return False
        return ExtendedKeyUsageOID.CLIENT_AUTH in usages

    # The router certificate keeps its names and gains new --host ones (then it is issued again); one issued
    # for server use only (before meshes) is issued again for both.
    had = set() if new_ca else names_of(folder / "router.pem")
    router_names = [*sorted(had), *(h for h in dict.fromkeys(map(canonical, hosts)) if h not in had)]

    def issue(stem: str, common_name: str, server: bool) -> None:
        cert_path, key_path = folder / f"{stem}.pem", folder / f"{stem}.key"
        if (not new_ca and cert_path.exists() and key_path.exists()
                and not (server and (set(router_names) - had or not usable_as_client(cert_path)))):
            return
        key = ec.generate_private_key(ec.SECP256R1())
        builder = (x509.CertificateBuilder()
                   .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
                   .issuer_name(ca.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
                   .not_valid_before(now - datetime.timedelta(minutes=5))
                   .not_valid_after(now + datetime.timedelta(days=CERT_DAYS))
                   .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                   .add_extension(x509.ExtendedKeyUsage(  # a router is also its peer router's client (MESH)
                       [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH] if server
                       else [ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False))
        if server:
            names: list[x509.GeneralName] = []
            for host in router_names:
                try:
                    names.append(x509.IPAddress(ipaddress.ip_address(host)))
                except ValueError:
                    names.append(x509.DNSName(host))
            builder = builder.add_extension(x509.SubjectAlternativeName(names), critical=False)
        cert = builder.sign(ca_key, hashes.SHA256())
        _write_private(key_path, pem_key(key))
        _write_private(cert_path, cert.public_bytes(serialization.Encoding.PEM))
        written.extend([cert_path, key_path])

    issue("router", "router", server=True)
    for role in ROLES:
        issue(role, role, server=False)
    return written


def _credentials(folder: Path, role: str) -> dict[str, str]:
    path = folder / f"{role}.json"
    try:
        creds = json.loads(path.read_text())
        if not (isinstance(creds.get("user"), str) and isinstance(creds.get("password"), str)):
            raise ValueError("needs string fields user and password")
    except (OSError, ValueError) as e:
        raise SecretsError(f"{path}: {e} (run `facefind secrets init {folder}`)") from None
    return creds


def secrets_dir(explicit: str | Path | None = None) -> Path | None:
    """The secrets folder in use: `explicit` (a --secrets flag), else $FACEFIND_SECRETS, else None (no auth).
    A $FACEFIND_SECRETS that is not a folder raises SecretsEnvError (one line, exit 2)."""
    if explicit is not None:
        return Path(explicit) if explicit else None
    value = os.environ.get(ENV)
    if not value:
        return None
    path = Path(value)
    if not path.is_dir():
        what = "is a file, not a folder" if path.exists() else "no such folder"
        raise SecretsEnvError(f"{ENV}={value}: {what} (`facefind secrets init DIR` writes one; empty: no auth)")
    return path


def client_settings(role: str, folder: str | Path | None = None) -> dict[str, Any]:
    """Zenoh config entries (path -> value) for a session acting as `role`: its usrpwd and, when the folder
    has its certificate, the TLS client side (CA to check the router, certificate for mutual TLS). {} when
    no secrets folder is configured."""
    if role not in ROLES:
        raise ValueError(f"role {role!r} not one of {ROLES}")
    path = secrets_dir(folder)
    if path is None:
        return {}
    try:
        creds = _credentials(path, role)
    except SecretsError as e:
        if folder is None:  # from the environment: the deployment's to fix, one line
            raise SecretsEnvError(f"{ENV}: {e}") from None
        raise
    out: dict[str, Any] = {"transport/auth/usrpwd/user": creds["user"],
                           "transport/auth/usrpwd/password": creds["password"]}
    if (path / f"{role}.pem").exists() and (path / "ca.pem").exists():
        out.update({"transport/link/tls/root_ca_certificate": str((path / "ca.pem").resolve()),
                    "transport/link/tls/connect_certificate": str((path / f"{role}.pem").resolve()),
                    "transport/link/tls/connect_private_key": str((path / f"{role}.key").resolve()),
                    "transport/link/tls/enable_mtls": True})
    return out
