"""Key material for `--secure`: a per-run certificate authority, one certificate per
participant, the access-control policy, and the zenohd config for the router image.

A secure directory holds

    ca.pem                 the run's CA certificate (copy it to every host)
    <role>-<id>.pem/.key   one certificate + private key (0600) per participant, CN
                           "<role>-<id>" (e.g. anchor-3): the access-control subject
    policy.json5           the `access_control` section every enforcing node loads
    router.json5           a complete zenohd config for the official router image

and the CA's private key is not among them: it is kept in a directory of its own, DIR-ca/
(0700, the key 0600; `ca_dir`), to issue more certificates later (an observer's), or
deleted once the run's certificates are issued (`keep_ca=False`, launch's
`--ca-key delete`). Certificates are valid one day by default (`days`): a run lasts
minutes. `toatrack cert observer RUN_DIR` issues a read-only observer's certificate
(CN observer-0, the subject every policy names: topology.ROLES["observer"]).

Keys are ECDSA P-256 (fast to make, and what rustls, inside Zenoh, verifies natively).
Every leaf certificate is valid for client and server authentication (a peer both
listens and connects) with subject alternative names 127.0.0.1 and localhost plus any
given (`--san`): Zenoh checks the listener's name against the endpoint a session
connects to.

    python -m toatrack.security DIR --scenario example1 --run-id demo [--san 10.0.0.5]
    toatrack cert observer RUN_DIR [--name NAME]      # RUN_DIR/observers/NAME/
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import json
import os
import re
import shutil
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.asymmetric.types import (
    CertificateIssuerPrivateKeyTypes,
    PrivateKeyTypes,
)
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from .identity import CA_CERT, CA_KEY, POLICY, ROUTER_CONFIG, Identity, SecurityError

if TYPE_CHECKING:
    from .services.topology import Node

_Key = ec.EllipticCurvePrivateKey  # every key this module makes
_SigningKey = CertificateIssuerPrivateKeyTypes  # a CA's key, as loaded back

DEFAULT_SANS = ("127.0.0.1", "localhost")
DEFAULT_DAYS = 1.0  # certificate lifetime: a run lasts minutes (issue 15: was 30 days)
CA_DIR_SUFFIX = "-ca"  # DIR's CA key lives in DIR-ca/, not beside the node keys
OBSERVER_CN = "observer-0"  # topology.observer_node().common_name
OBSERVERS = "observers"  # RUN_DIR/observers/<name>/: one directory per observer issued
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9-]{0,62}$")
KEY_MODE = 0o600


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "toatrack"),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _san(names: Iterable[str]) -> x509.SubjectAlternativeName:
    out: list[x509.GeneralName] = []
    for n in dict.fromkeys(names):
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(n)))
        except ValueError:
            out.append(x509.DNSName(n))
    return x509.SubjectAlternativeName(out)


def _validity(days: float) -> tuple[dt.datetime, dt.datetime]:
    now = dt.datetime.now(dt.UTC)
    return now - dt.timedelta(minutes=5), now + dt.timedelta(days=days)  # 5 min clock skew


def make_ca(label: str, days: float = DEFAULT_DAYS) -> tuple[x509.Certificate, _Key]:
    """(certificate, private key) of a new CA that can sign leaves only (path length 0)."""
    key = ec.generate_private_key(ec.SECP256R1())
    start, end = _validity(days)
    name = _name(f"toatrack CA {label}")
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(start).not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True,
                                         crl_sign=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False,
                                         decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                           critical=False)
            .sign(key, hashes.SHA256()))
    return cert, key


def issue(ca_cert: x509.Certificate, ca_key: _SigningKey, common_name: str,
          sans: Iterable[str] = DEFAULT_SANS, days: float = DEFAULT_DAYS
          ) -> tuple[x509.Certificate, _Key]:
    """(certificate, private key) of a leaf for `common_name`, signed by the CA."""
    key = ec.generate_private_key(ec.SECP256R1())
    start, end = _validity(days)
    end = min(end, ca_cert.not_valid_after_utc)
    cert = (x509.CertificateBuilder().subject_name(_name(common_name))
            .issuer_name(ca_cert.subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start).not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False,
                                         crl_sign=False, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False,
                                         decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                  ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(_san(sans), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(
                ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))
    return cert, key


def _write_cert(cert: x509.Certificate, path: Path) -> None:
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _write_key(key: PrivateKeyTypes, path: Path) -> None:
    """A private key, created 0600 (never world-readable, not even for a moment)."""
    data = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, KEY_MODE)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, KEY_MODE)  # an existing file keeps its mode through O_CREAT


def ca_dir_of(directory: Path | str) -> Path:
    """Where a secure directory's CA key is kept by default: its sibling DIR-ca/."""
    d = Path(directory)
    return d.with_name(d.name + CA_DIR_SUFFIX)


def _ca_key_paths(directory: Path, ca_dir: Path | None) -> list[Path]:
    """Where the CA key may be: its own directory, or (older runs) beside the node keys."""
    return [(ca_dir or ca_dir_of(directory)) / CA_KEY, directory / CA_KEY]


def _load_ca(directory: Path, ca_dir: Path | None = None
             ) -> tuple[x509.Certificate, _SigningKey | None]:
    """(CA certificate, its private key or None when it was deleted)."""
    cert = x509.load_pem_x509_certificate((directory / CA_CERT).read_bytes())
    for path in _ca_key_paths(directory, ca_dir):
        if path.is_file():
            # the CA's key as this module wrote it (an EC key)
            return cert, cast(_SigningKey,
                              serialization.load_pem_private_key(path.read_bytes(), None))
    return cert, None


def _private_dir(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    os.chmod(path, 0o700)
    return path


def delete_ca_key(directory: Path | str, ca_dir: Path | str | None = None) -> list[Path]:
    """Delete the CA's private key (no certificate can be issued for this run after);
    the paths removed."""
    d = Path(directory)
    cad = Path(ca_dir) if ca_dir is not None else ca_dir_of(d)
    gone = []
    for path in _ca_key_paths(d, cad):
        if path.is_file():
            path.unlink()
            gone.append(path)
    try:
        cad.rmdir()  # only if empty
    except OSError:
        pass
    return gone


def write_material(directory: Path | str, common_names: Iterable[str], *, label: str,
                   policy: dict | None = None, sans: Iterable[str] = (),
                   router_sans: Iterable[str] = (), days: float = DEFAULT_DAYS,
                   ca_dir: Path | str | None = None) -> Path:
    """Write a CA (or reuse the directory's) and one certificate per common name.

    The CA key goes to `ca_dir` (default DIR-ca/), never beside the node keys. An existing
    certificate is kept (a restarted service keeps its identity); a new name gets a new
    one signed by the same CA (SecurityError if its key was deleted). `router_sans` are
    added to the router's certificate (the names other hosts connect to it by)."""
    d = _private_dir(Path(directory))
    cad = Path(ca_dir) if ca_dir is not None else ca_dir_of(d)
    if (d / CA_CERT).is_file():
        ca_cert, ca_key = _load_ca(d, cad)
    else:
        ca_cert, ca_key = make_ca(label, days)
        _write_key(ca_key, _private_dir(cad) / CA_KEY)
        _write_cert(ca_cert, d / CA_CERT)
    for cn in common_names:
        ident = Identity(d, cn)
        if ident.cert.is_file() and ident.key.is_file():
            continue
        if ca_key is None:
            raise SecurityError(f"no CA key for {d} (deleted after the run's certificates "
                                f"were issued): cannot issue {cn}")
        extra = list(router_sans) if cn.startswith("router-") else []
        cert, key = issue(ca_cert, ca_key, cn, [*DEFAULT_SANS, *sans, *extra], days)
        _write_key(key, ident.key)
        _write_cert(cert, ident.cert)
    if policy is not None:
        (d / POLICY).write_text(json.dumps(policy, indent=1) + "\n")
    return d


def router_config(ident: Identity, policy: dict, listen: Iterable[str], *,
                  root: str | Path | None = None) -> dict:
    """A complete zenohd config: router mode, TLS only, mutual TLS, the policy."""
    return {"mode": "router", "listen": {"endpoints": list(listen)},
            "connect": {"endpoints": []},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True}},
            "transport": {"link": {"protocols": ["tls"], "tls": ident.tls(root)}},
            "access_control": policy}


def write_run(directory: Path | str, table: list[Node], run_id: str, *, sans: Iterable[str] = (),
              router_sans: Iterable[str] = (),
              router_listen: Iterable[str] = ("tls/127.0.0.1:7447",),
              root: str | Path | None = None, peers: bool = False,
              days: float = DEFAULT_DAYS, ca_dir: Path | str | None = None,
              observers: Iterable[str] = (), keep_ca: bool = True) -> Path:
    """Everything a secure run needs, from its node table (topology.nodes, the runner
    included): the CA, a certificate per node, policy.json5 and router.json5; an observer
    directory per name in `observers`; then, unless `keep_ca`, the CA key deleted."""
    from .messages import valid_run_id
    from .services import topology

    if not valid_run_id(run_id):
        raise SecurityError(f"run id must be letters, digits and '-': {run_id!r}")
    if days <= 0:
        raise SecurityError(f"certificate lifetime must be > 0 days: {days:g}")
    policy = topology.access_policy(table, run_id, peers=peers)
    d = write_material(directory, [n.common_name for n in table], label=run_id,
                       policy=policy, sans=sans, router_sans=router_sans, days=days,
                       ca_dir=ca_dir)
    router = Identity(d, next(n.common_name for n in table if n.relays))
    conf = router_config(router, policy, router_listen, root=root)
    (d / ROUTER_CONFIG).write_text(json.dumps(conf, indent=1) + "\n")
    for name in observers:
        issue_observer(d, name, days=days, sans=sans, ca_dir=ca_dir)
    if not keep_ca:
        delete_ca_key(d, ca_dir)
    return d


def secure_dir_of(path: Path | str) -> Path:
    """A run directory's secure directory (RUN_DIR/secure), or the path itself."""
    p = Path(path)
    return p / "secure" if (p / "secure" / CA_CERT).is_file() else p


def issue_observer(directory: Path | str, name: str = "default", *,
                   out: Path | str | None = None, days: float = DEFAULT_DAYS,
                   sans: Iterable[str] = (), ca_dir: Path | str | None = None) -> Path:
    """A read-only observer's directory, for `--secure DIR` or security.Identity(DIR,
    "observer-0"): ca.pem, observer-0.pem and its key (0600), signed by the run's CA; by
    default RUN_DIR/observers/<name>/ beside the run's secure directory. Its CN is the
    policy's observer subject (subscribe to estimates, commands and health; publish
    nothing), so it works with a router already running."""
    if not NAME_RE.match(name or ""):
        raise SecurityError(f"observer name must be letters, digits and '-': {name!r}")
    d = secure_dir_of(directory)
    if not (d / CA_CERT).is_file():
        raise SecurityError(f"no {CA_CERT} in {d}: not a secure run directory")
    cad = Path(ca_dir) if ca_dir is not None else ca_dir_of(d)
    ca_cert, ca_key = _load_ca(d, cad)
    if ca_key is None:
        raise SecurityError(f"the CA key of {d} was deleted (--ca-key delete): issue "
                            "observers at launch (--observer NAME)")
    target = Path(out) if out is not None else d.parent / OBSERVERS / name
    ident = Identity(target, OBSERVER_CN)
    if ident.cert.exists() or ident.key.exists():
        raise SecurityError(f"{target} holds an observer certificate already")
    _private_dir(target)
    shutil.copyfile(d / CA_CERT, target / CA_CERT)
    cert, key = issue(ca_cert, ca_key, OBSERVER_CN, [*DEFAULT_SANS, *sans], days)
    _write_key(key, ident.key)
    _write_cert(cert, ident.cert)
    return target


def generate_run(directory: Path | str, scenario: str = "example1", run_id: str = "default",
                 *, overrides: Iterable[str] = (), **kw: Any) -> Path:
    """`write_run` for a scenario's node table."""
    from .scenario import load_scenario
    from .services import topology

    table = topology.nodes(load_scenario(scenario, list(overrides)), include_runner=True)
    return write_run(directory, table, run_id, **kw)


def add_key_args(p: argparse.ArgumentParser, days_flag: str = "--days") -> None:
    """The flags of the key material's lifetime and of the CA key (launch and this CLI)."""
    p.add_argument(days_flag, dest="cert_days", type=_positive_days, default=DEFAULT_DAYS,
                   metavar="DAYS", help="certificate lifetime in days (default 1)")
    p.add_argument("--ca-key", choices=("keep", "delete"), default="keep",
                   help="the run's CA private key: keep it 0600 in its own directory "
                        "(<secure dir>-ca/, to issue observers later: the default), or "
                        "delete it once the certificates are issued")
    p.add_argument("--observer", dest="observers", action="append", default=[],
                   metavar="NAME", help="also issue a read-only observer certificate, in "
                                        "<run>/observers/NAME/ (repeatable)")


def key_options(args: argparse.Namespace) -> dict:
    """write_run's keywords from add_key_args' flags."""
    return {"days": args.cert_days, "keep_ca": args.ca_key == "keep",
            "observers": list(args.observers)}


def _positive_days(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not v > 0 or v != v or v == float("inf"):
        raise argparse.ArgumentTypeError(f"must be > 0 days, got {text}")
    return v


def cert_parser(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """`toatrack cert observer RUN_DIR`: the flags."""
    p.add_argument("kind", choices=("observer",), help="what to issue (observer: read-only)")
    p.add_argument("run_dir", type=Path, help="the run's directory (or its secure directory)")
    p.add_argument("--name", default="default", help="the observer's name (its directory)")
    p.add_argument("--out", type=Path, default=None,
                   help="write it here (default RUN_DIR/observers/NAME/)")
    p.add_argument("--days", type=_positive_days, default=DEFAULT_DAYS,
                   help="lifetime in days (default 1; never past the CA's)")
    p.add_argument("--san", action="append", default=[], help="extra subject alternative "
                                                              "name (repeatable)")
    return p


def cert_main(argv: list[str] | None = None) -> int:
    """`toatrack cert observer RUN_DIR`: one line and exit status 2 on any problem."""
    args = cert_parser(argparse.ArgumentParser(
        prog="toatrack cert", description="Issue a read-only observer certificate for a "
        "secure run (its CA key kept: launch's default --ca-key keep).")).parse_args(argv)
    try:
        out = issue_observer(args.run_dir, args.name, out=args.out, days=args.days,
                             sans=args.san)
    except (SecurityError, ValueError, OSError) as exc:
        print(f"toatrack cert: {exc}", file=sys.stderr)
        return 2
    print(f"{out}  (read-only: estimates, commands, health; connect with --secure {out} "
          f"or security.Identity({str(out)!r}, {OBSERVER_CN!r}))")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m toatrack.security", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("directory", type=Path)
    p.add_argument("--scenario", default="example1")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="FIELD=VALUE")
    p.add_argument("--run-id", default="default", help="the policy names the run's keys")
    p.add_argument("--san", action="append", default=[],
                   help="extra subject alternative name for every certificate (repeatable; "
                        "in peer mode each host's address)")
    p.add_argument("--router-san", action="append", default=[],
                   help="extra name for the router's certificate (its address other hosts "
                        "connect to)")
    p.add_argument("--router-listen", action="append", default=None,
                   help="router.json5's listen endpoint (default tls/127.0.0.1:7447)")
    p.add_argument("--root", default=None,
                   help="the directory's path where router.json5 is used (e.g. /secure in "
                        "a container)")
    p.add_argument("--peer-mode", action="store_true",
                   help="a policy for services in peer mode (the router a subject too)")
    add_key_args(p)
    args = p.parse_args(argv)
    try:
        d = generate_run(args.directory, args.scenario, args.run_id, overrides=args.overrides,
                         sans=args.san, router_sans=args.router_san,
                         router_listen=args.router_listen or ["tls/127.0.0.1:7447"],
                         root=args.root, peers=args.peer_mode, **key_options(args))
    except (SecurityError, ValueError, OSError) as exc:
        print(f"toatrack security: {exc}", file=sys.stderr)
        return 2
    print(d)
    return 0


if __name__ == "__main__":
    sys.exit(main())
