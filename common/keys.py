"""`forkpath keys`: the certificates of the secure link (the only module importing `cryptography`).

`forkpath keys init DIR` makes a certificate authority and one certificate per role: the drone
(`drone1`), `groundstation`, `operator` and `viewer`; `forkpath keys add drone2 --dir DIR` adds one more.
Zenoh's mutual TLS checks every peer's certificate against the CA, and its access control matches
the certificate's common name (the role) against the rules in common.transport: the name *is* the
role, so a certificate is made only for a known role or a drone id.

Files in DIR: `ca.pem` (every node needs it), `ca.key` (signs new certificates: keep it on the
machine that ran `keys init`, never on a drone), `<name>.pem` + `<name>.key` per role. Private keys
are written 0600, and nothing is ever overwritten: an existing file is an error.
"""

from __future__ import annotations

import argparse
import datetime
import os
import re
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from common.cli import UserError

ROLES = ("groundstation", "operator", "viewer")  # the fixed roles; any other valid name is a drone id
DEFAULT_DRONE = "drone1"
CA_NAME = "ca"
VALID_DAYS = 3650  # a private CA for one fleet; revoke by making a new CA (keys init in a new folder)
_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")  # the drone-id rule of common.messages, so a CN fits in a key


class KeysError(UserError):
    """A certificate that cannot be made or read (bad name, existing file, missing CA)."""


def check_name(name: str) -> str:
    if not _NAME.match(name) or name == CA_NAME:
        raise KeysError(f"certificate name {name!r} must match [A-Za-z0-9_-]{{1,64}} and not be {CA_NAME!r}")
    return name


def paths(keys_dir: str | Path, name: str) -> tuple[Path, Path]:
    """(certificate, private key) of `name` in keys_dir."""
    d = Path(keys_dir)
    return d / f"{name}.pem", d / f"{name}.key"


def _write_new(path: Path, data: bytes, mode: int) -> None:
    """Create path with mode; an existing file is never overwritten (O_EXCL)."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    except FileExistsError:
        raise KeysError(f"{path} exists; keys are never overwritten (remove it yourself to replace it)") from None
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, mode)  # O_CREAT's mode is masked by the umask


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def _name(cn: str) -> x509.Name:
    return x509.Name(
        [x509.NameAttribute(NameOID.ORGANIZATION_NAME, "forkpath"), x509.NameAttribute(NameOID.COMMON_NAME, cn)]
    )


def _key_usage(**allowed: bool) -> x509.KeyUsage:
    """A KeyUsage allowing only the named uses."""
    uses = ("digital_signature", "content_commitment", "key_encipherment", "data_encipherment", "key_agreement")
    uses_ca = ("key_cert_sign", "crl_sign", "encipher_only", "decipher_only")
    return x509.KeyUsage(**{u: allowed.get(u, False) for u in (*uses, *uses_ca)})


def _builder(subject: x509.Name, issuer: x509.Name, public_key: ec.EllipticCurvePublicKey) -> x509.CertificateBuilder:
    now = datetime.datetime.now(datetime.UTC)
    return (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(issuer)
        .public_key(public_key)
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))  # tolerate a little clock skew between machines
        .not_valid_after(now + datetime.timedelta(days=VALID_DAYS))
    )


def init(keys_dir: str | Path, names: tuple[str, ...] = (DEFAULT_DRONE, *ROLES)) -> list[Path]:
    """Make a CA and a certificate per name in keys_dir (created 0700). Returns the files written."""
    d = Path(keys_dir)
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    for name in names:
        check_name(name)
    ca_cert_path, ca_key_path = paths(d, CA_NAME)
    if ca_cert_path.exists() or ca_key_path.exists():
        raise KeysError(f"{d} already holds a CA; use `forkpath keys add NAME --dir {d}` to add a certificate")
    key = ec.generate_private_key(ec.SECP256R1())
    subject = _name(f"forkpath CA {os.urandom(4).hex()}")
    cert = (
        _builder(subject, subject, key.public_key())
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(_key_usage(key_cert_sign=True, crl_sign=True), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    _write_new(ca_key_path, _key_pem(key), 0o600)
    _write_new(ca_cert_path, cert.public_bytes(serialization.Encoding.PEM), 0o644)
    written = [ca_cert_path, ca_key_path]
    for name in names:
        written += add(d, name)
    return written


def add(keys_dir: str | Path, name: str) -> list[Path]:
    """Sign a certificate with common name `name` by the CA in keys_dir. Returns the files written."""
    check_name(name)
    ca_cert_path, ca_key_path = paths(keys_dir, CA_NAME)
    if not ca_key_path.is_file():
        raise KeysError(f"no CA in {keys_dir} (make one with `forkpath keys init {keys_dir}`)")
    cert_path, key_path = paths(keys_dir, name)
    if cert_path.exists() or key_path.exists():
        raise KeysError(f"{cert_path} exists; keys are never overwritten")
    ca_cert = x509.load_pem_x509_certificate(ca_cert_path.read_bytes())
    ca_key = serialization.load_pem_private_key(ca_key_path.read_bytes(), password=None)
    if not isinstance(ca_key, ec.EllipticCurvePrivateKey):
        raise KeysError(f"{ca_key_path} is not an EC private key made by `forkpath keys init`")
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (
        _builder(_name(name), ca_cert.subject, key.public_key())
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(_key_usage(digital_signature=True), critical=True)
        .add_extension(
            x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False
        )  # every node both listens and connects
        .add_extension(x509.SubjectAlternativeName([x509.DNSName(name)]), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_cert.public_key()), critical=False)  # type: ignore[arg-type]
        .sign(ca_key, hashes.SHA256())
    )
    _write_new(key_path, _key_pem(key), 0o600)
    _write_new(cert_path, cert.public_bytes(serialization.Encoding.PEM), 0o644)
    return [cert_path, key_path]


def common_name(cert_path: str | Path) -> str:
    """The common name (the role) of a PEM certificate."""
    cert = x509.load_pem_x509_certificate(Path(cert_path).read_bytes())
    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(names[0].value) if names else ""


def names_in(keys_dir: str | Path) -> list[str]:
    """Common names of the certificates in keys_dir (not the CA's), sorted."""
    out = []
    for p in sorted(Path(keys_dir).glob("*.pem")):
        if p.stem != CA_NAME:
            try:
                out.append(common_name(p))
            except ValueError:
                continue  # not a certificate: not a role either
    return sorted(set(out))


# --------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True)
    p_init = sub.add_parser("init", help="make a CA and certificates for drone1, groundstation, operator, viewer")
    p_init.add_argument("dir", help="folder for the keys (created 0700; existing keys are never overwritten)")
    p_init.add_argument(
        "--drone", action="append", default=None, help=f"drone id(s) to make certificates for (default {DEFAULT_DRONE})"
    )
    p_add = sub.add_parser("add", help="sign one more certificate (a drone id or a role) with the CA in DIR")
    p_add.add_argument("name", help="drone id or role, e.g. drone2")
    p_add.add_argument("--dir", default="keys", help="folder made by `keys init` (default: keys)")


def run(args: argparse.Namespace) -> int:
    if args.action == "init":
        written = init(args.dir, (*(args.drone or [DEFAULT_DRONE]), *ROLES))
    else:
        written = add(args.dir, args.name)
    for p in written:
        print(p)
    print(
        f"copy {Path(args.dir) / 'ca.pem'} and the drone's <drone>.pem/.key to the drone; "
        f"keep {Path(args.dir) / 'ca.key'} off the drone"
    )
    return 0
