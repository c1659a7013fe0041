"""A deployment's small certificate authority for mutual TLS (``[security] mode = "mtls"``).

``flipper security init DIR`` (the default ``--mode mtls``) makes, with the ``cryptography``
package:

- ``DIR/ca.pem`` and ``DIR/ca.key``: a self-signed CA (ECDSA P-256, ``CA:TRUE``,
  path length 0) whose only job is to sign this deployment's identities. Keep ``ca.key``
  off the robot: it is needed only to issue certificates again;
- per identity (:data:`shared.deployment.IDENTITIES`) ``DIR/<identity>.pem`` (its
  certificate, signed by the CA, common name = the identity, usable for TLS server and
  client authentication) and ``DIR/<identity>.key`` (its private key, mode 0600).

The common name is what the routers' access control matches (``cert_common_names``). The
router's certificate also names the hosts clients and other routers reach it by (subject
alternative names, ``--router-host``): zenoh checks the name on connect, so a client (or a
router linking to another) accepts only the router's certificate at a router's address, not
any identity's.

Everything read back is checked before a session opens (:func:`check_identity`): the files
exist and the keys are private, the certificate is this CA's, it is for that identity, it
is valid now, and the key belongs to it; each failure is a :class:`CertificateError` that
names the file.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import stat
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

CA_CERT = "ca.pem"
CA_KEY = "ca.key"
DEFAULT_ROUTER_HOSTS = ("127.0.0.1", "localhost")
DEFAULT_DAYS = 825  # the longest lifetime common TLS clients accept for a leaf certificate
_BACKDATE = dt.timedelta(minutes=5)  # tolerate clocks a little behind the issuing machine's


class CertificateError(ValueError):
    """A certificate or key file that cannot be used; the message names the file."""


@dataclass(frozen=True)
class IdentityFiles:
    """The files a session of one identity needs under mutual TLS."""

    ca: Path
    certificate: Path
    key: Path


def cert_file(directory: str | Path, identity: str) -> Path:
    return Path(directory) / f"{identity}.pem"


def key_file(directory: str | Path, identity: str) -> Path:
    return Path(directory) / f"{identity}.key"


def ca_file(directory: str | Path) -> Path:
    return Path(directory) / CA_CERT


def ca_key_file(directory: str | Path) -> Path:
    return Path(directory) / CA_KEY


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )


def _cert_pem(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def _alt_name(host: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def make_ca(
    common_name: str, days: int, now: dt.datetime | None = None
) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A new CA key and its self-signed certificate, valid ``days`` from ``now``."""
    now = now or _now()
    key = ec.generate_private_key(ec.SECP256R1())
    name = _name(common_name)
    usage = x509.KeyUsage(
        digital_signature=True,
        key_cert_sign=True,
        crl_sign=True,
        content_commitment=False,
        key_encipherment=False,
        data_encipherment=False,
        key_agreement=False,
        encipher_only=False,
        decipher_only=False,
    )
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - _BACKDATE)
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(usage, critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def issue(
    ca_key: ec.EllipticCurvePrivateKey,
    ca_cert: x509.Certificate,
    identity: str,
    hosts: Sequence[str],
    days: int,
    now: dt.datetime | None = None,
) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A new key and certificate for ``identity`` (common name), signed by the CA, valid
    ``days`` from ``now``, naming ``hosts`` (IP addresses or DNS names) as its own."""
    now = now or _now()
    key = ec.generate_private_key(ec.SECP256R1())
    names = [_alt_name(h) for h in hosts] or [x509.DNSName(identity)]
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(identity))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - _BACKDATE)
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
            ),
            critical=False,
        )
        .add_extension(x509.SubjectAlternativeName(names), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
            critical=False,
        )
        .sign(ca_key, hashes.SHA256())
    )
    return key, cert


def write_new_file(path: Path, data: bytes, mode: int) -> None:
    """Create ``path`` (never over an existing file) with ``mode`` from the start."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    try:
        os.fchmod(fd, mode)
        os.write(fd, data)
    finally:
        os.close(fd)


def prepare_directory(d: Path, files: Sequence[Path], *, force: bool) -> None:
    """Make the credentials directory ``d`` (0700) for ``files``: FileExistsError naming
    those already there unless ``force``, which removes them (never a silent overwrite)."""
    existing = [f for f in files if f.exists()]
    if existing and not force:
        raise FileExistsError(
            f"{d} already has credentials ({', '.join(f.name for f in existing)}); "
            f"--force replaces them all"
        )
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    for f in existing:
        f.unlink()


def check_private(path: Path, what: str, *, private: bool = True) -> Path:
    """``path`` if it is a regular file (and, ``private``, readable by its owner only);
    CertificateError naming it otherwise."""
    try:
        st = path.stat()
    except FileNotFoundError:
        raise CertificateError(
            f"{what} {path} does not exist (flipper security init makes it)"
        ) from None
    if not stat.S_ISREG(st.st_mode):
        raise CertificateError(f"{what} {path} is not a file")
    if private and st.st_mode & 0o077:
        raise CertificateError(
            f"{what} {path} is readable by others (mode {stat.S_IMODE(st.st_mode):o}); chmod 600 it"
        )
    return path


def init_certificates(
    directory: str | Path,
    identities: Sequence[str],
    *,
    router_hosts: Sequence[str] = DEFAULT_ROUTER_HOSTS,
    days: int = DEFAULT_DAYS,
    force: bool = False,
    ca_name: str = "flipper deployment CA",
) -> list[Path]:
    """Make ``directory`` (0700) with a new CA and a certificate and key per identity (the
    ``router`` one naming ``router_hosts``). Existing files are never overwritten unless
    ``force``. Returns the files written."""
    if days < 1:
        raise ValueError(f"days must be at least 1, got {days}")
    if not router_hosts:
        raise ValueError("the router certificate needs at least one host name or address")
    d = Path(directory)
    files = [ca_file(d), ca_key_file(d)]
    for ident in identities:
        files += [cert_file(d, ident), key_file(d, ident)]
    prepare_directory(d, files, force=force)
    ca_key, ca_cert = make_ca(ca_name, days)
    write_new_file(ca_file(d), _cert_pem(ca_cert), 0o644)
    write_new_file(ca_key_file(d), _key_pem(ca_key), 0o600)
    for ident in identities:
        hosts = list(router_hosts) if ident == "router" else [ident]
        key, cert = issue(ca_key, ca_cert, ident, hosts, days)
        write_new_file(cert_file(d, ident), _cert_pem(cert), 0o644)
        write_new_file(key_file(d, ident), _key_pem(key), 0o600)
    return files


# ---------------------------------------------------------------------------------------------
# reading back


def _read(path: Path, what: str, *, private: bool) -> bytes:
    check_private(path, what, private=private)
    try:
        return path.read_bytes()
    except OSError as exc:
        raise CertificateError(f"cannot read {path}: {exc}") from None


def load_certificate(path: Path, what: str) -> x509.Certificate:
    data = _read(path, what, private=False)
    try:
        return x509.load_pem_x509_certificate(data)
    except ValueError as exc:
        raise CertificateError(f"{what} {path} is not a PEM certificate: {exc}") from None


def _valid_now(cert: x509.Certificate, path: Path, what: str, now: dt.datetime) -> None:
    if now < cert.not_valid_before_utc:
        raise CertificateError(
            f"{what} {path} is not valid before {cert.not_valid_before_utc:%Y-%m-%d %H:%M} UTC "
            f"(is this machine's clock right?)"
        )
    if now > cert.not_valid_after_utc:
        raise CertificateError(
            f"{what} {path} expired on {cert.not_valid_after_utc:%Y-%m-%d %H:%M} UTC "
            f"(flipper security init --force issues new ones)"
        )


def check_identity(
    directory: str | Path, identity: str, now: dt.datetime | None = None
) -> IdentityFiles:
    """The CA, certificate and key files of ``identity``, checked: present, key private,
    signed by this directory's CA, common name = ``identity``, valid now, key matching.
    :class:`CertificateError` naming the file otherwise."""
    now = now or _now()
    d = Path(directory)
    ca_path, cert_path, key_path = ca_file(d), cert_file(d, identity), key_file(d, identity)
    ca = load_certificate(ca_path, "the deployment's CA certificate")
    _valid_now(ca, ca_path, "the deployment's CA certificate", now)
    what = f"the certificate of {identity!r}"
    cert = load_certificate(cert_path, what)
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature):
        raise CertificateError(
            f"{what} {cert_path} is not signed by the deployment's CA {ca_path}"
        ) from None
    names = [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
    if names != [identity]:
        raise CertificateError(f"{what} {cert_path} is issued to {names}, not {identity!r}")
    _valid_now(cert, cert_path, what, now)
    key_data = _read(key_path, f"the private key of {identity!r}", private=True)
    try:
        key = serialization.load_pem_private_key(key_data, password=None)
    except (ValueError, TypeError) as exc:
        raise CertificateError(f"{key_path} is not an unencrypted PEM private key: {exc}") from None
    pub = serialization.PublicFormat.SubjectPublicKeyInfo
    enc = serialization.Encoding.DER
    if key.public_key().public_bytes(enc, pub) != cert.public_key().public_bytes(enc, pub):
        raise CertificateError(f"{key_path} is not the key of {cert_path}")
    return IdentityFiles(ca_path.resolve(), cert_path.resolve(), key_path.resolve())


__all__ = [
    "CertificateError",
    "DEFAULT_DAYS",
    "DEFAULT_ROUTER_HOSTS",
    "IdentityFiles",
    "ca_file",
    "ca_key_file",
    "cert_file",
    "check_identity",
    "check_private",
    "init_certificates",
    "issue",
    "key_file",
    "load_certificate",
    "make_ca",
    "prepare_directory",
    "write_new_file",
]
