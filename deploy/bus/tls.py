"""Certificates of ``--transport tls``: a certificate authority, and one key and certificate
per process whose common name is the process's name, which the router's access control
matches (``cert_common_names``), so a process's rights follow the certificate it holds.

Keys are ECDSA P-256, certificates X.509 v3 signed with SHA-256 by the ``cryptography``
package (the optional extra ``tls``). A client certificate is for client authentication only;
the router's also for server authentication, naming the hosts clients reach it by (IP
addresses or DNS names), which each client checks against the endpoint it connects to.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bus_schema.files import atomic_write_bytes

CA_CERT = "ca.pem"
CA_KEY = "ca.key"
CA_NAME = "lcdm CA"
VALID_DAYS = 365
"""How long a certificate made here is valid (the CA: twice as long)."""


def require_cryptography() -> None:
    """ImportError saying how to install it, unless ``cryptography`` can be imported."""
    try:
        import cryptography  # noqa: F401
    except ImportError as err:
        raise ImportError(
            "--transport tls needs the cryptography package: "
            "pip install -c constraints.txt '.[tls]'"
        ) from err


@dataclass(frozen=True)
class Authority:
    """A certificate authority: its private key and its self-signed certificate."""

    key: Any  # cryptography's EllipticCurvePrivateKey (imported lazily)
    certificate: Any  # cryptography's x509.Certificate

    @property
    def certificate_pem(self) -> bytes:
        from cryptography.hazmat.primitives import serialization

        return self.certificate.public_bytes(serialization.Encoding.PEM)


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def _key_pem(key: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )


def new_authority(name: str = CA_NAME, days: int = 2 * VALID_DAYS) -> Authority:
    """A fresh CA (key and self-signed certificate, ``days`` valid)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = _now()
    usage = x509.KeyUsage(
        digital_signature=False,
        content_commitment=False,
        key_encipherment=False,
        data_encipherment=False,
        key_agreement=False,
        key_cert_sign=True,
        crl_sign=True,
        encipher_only=False,
        decipher_only=False,
    )
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(usage, critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return Authority(key, cert)


def write_authority(ca: Authority, directory: Path) -> None:
    """``directory/ca.pem`` (public) and ``directory/ca.key`` (mode 0600)."""
    atomic_write_bytes(Path(directory) / CA_CERT, ca.certificate_pem, mode=0o644)
    atomic_write_bytes(Path(directory) / CA_KEY, _key_pem(ca.key), mode=0o600)


def load_authority(directory: Path) -> Authority:
    """The CA in ``directory`` (``ca.pem``, ``ca.key``); ValueError naming the file and why."""
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    cert_path, key_path = Path(directory) / CA_CERT, Path(directory) / CA_KEY
    for path in (cert_path, key_path):
        if not path.is_file():
            raise ValueError(f"{path}: no such file (a CA directory holds {CA_CERT} and {CA_KEY})")
    try:
        cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
    except ValueError as err:
        raise ValueError(f"{cert_path}: not a PEM certificate ({err})") from None
    try:
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
    except (ValueError, TypeError) as err:
        raise ValueError(f"{key_path}: not an unencrypted PEM private key ({err})") from None
    if key.public_key().public_bytes(*_spki()) != cert.public_key().public_bytes(*_spki()):
        raise ValueError(f"{key_path}: not the key of {cert_path}")
    constraints = cert.extensions.get_extension_for_class(x509.BasicConstraints).value
    if not constraints.ca:
        raise ValueError(f"{cert_path}: not a CA certificate (basic constraints CA false)")
    return Authority(key, cert)


def _spki() -> tuple[Any, Any]:
    from cryptography.hazmat.primitives import serialization

    return serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo


def _san(hosts: Sequence[str]) -> Any:
    from cryptography import x509

    names: list[x509.GeneralName] = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    return x509.SubjectAlternativeName(names)


def issue(
    ca: Authority,
    name: str,
    hosts: Sequence[str] = (),
    not_before: dt.datetime | None = None,
    not_after: dt.datetime | None = None,
) -> tuple[bytes, bytes]:
    """A fresh key and a certificate with common name ``name`` signed by ``ca`` (PEM each),
    valid from now (or ``not_before``) for VALID_DAYS (or until ``not_after``). With
    ``hosts``, a server certificate naming them (the router's); else a client certificate."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.hazmat.primitives.serialization import Encoding
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    if not name or "," in name or "=" in name:
        raise ValueError(f"certificate name {name!r}: must be a plain process name")
    key = ec.generate_private_key(ec.SECP256R1())
    now = _now()
    purposes = [ExtendedKeyUsageOID.SERVER_AUTH] if hosts else [ExtendedKeyUsageOID.CLIENT_AUTH]
    builder = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
        .issuer_name(ca.certificate.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(not_before or now - dt.timedelta(minutes=5))
        .not_valid_after(not_after or now + dt.timedelta(days=VALID_DAYS))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage(purposes), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca.key.public_key()), critical=False
        )
    )
    if hosts:
        builder = builder.add_extension(_san(hosts), critical=False)
    cert = builder.sign(ca.key, hashes.SHA256())
    return _key_pem(key), cert.public_bytes(Encoding.PEM)


@dataclass(frozen=True)
class Identity:
    """Where one process's TLS files are: its key, its certificate, the CA's certificate."""

    key: Path
    certificate: Path
    root: Path


def write_identity(
    ca: Authority, name: str, directory: Path, hosts: Sequence[str] = (), root: Path | None = None
) -> Identity:
    """``directory/<name>.key`` and ``<name>.pem`` (mode 0600) from ``issue``, and the CA's
    certificate at ``root`` (default ``directory/ca.pem``) unless it is already there."""
    key_pem, cert_pem = issue(ca, name, hosts)
    directory = Path(directory)
    identity = Identity(
        directory / f"{name}.key", directory / f"{name}.pem", root or directory / CA_CERT
    )
    atomic_write_bytes(identity.key, key_pem, mode=0o600)
    atomic_write_bytes(identity.certificate, cert_pem, mode=0o600)
    if not identity.root.exists():
        atomic_write_bytes(identity.root, ca.certificate_pem, mode=0o644)
    return identity


def check_identity(identity: Identity, name: str, host: str | None = None) -> list[str]:
    """Why ``identity`` would not authenticate as ``name`` (each reason naming its file; empty
    when it would): the key is its certificate's, the CA at ``identity.root`` signed it, its
    common name is ``name``, it is valid now, and (``host``) it names the router's host."""
    from cryptography import x509
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives import serialization
    from cryptography.x509.oid import NameOID

    errors: list[str] = []
    try:
        root = x509.load_pem_x509_certificate(identity.root.read_bytes())
        cert = x509.load_pem_x509_certificate(identity.certificate.read_bytes())
        key = serialization.load_pem_private_key(identity.key.read_bytes(), password=None)
    except (OSError, ValueError, TypeError) as err:
        return [f"{identity.root.parent}: cannot read the TLS files ({err})"]
    if key.public_key().public_bytes(*_spki()) != cert.public_key().public_bytes(*_spki()):
        errors.append(f"{identity.key}: not the key of {identity.certificate}")
    try:
        cert.verify_directly_issued_by(root)
    except (InvalidSignature, ValueError, TypeError) as err:
        errors.append(f"{identity.certificate}: not signed by the CA in {identity.root} ({err!r})")
    common = [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
    if common != [name]:
        errors.append(f"{identity.certificate}: common name {common} is not [{name!r}]")
    now = _now()
    if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
        errors.append(
            f"{identity.certificate}: valid {cert.not_valid_before_utc:%Y-%m-%d %H:%M} to "
            f"{cert.not_valid_after_utc:%Y-%m-%d %H:%M} UTC, not now"
        )
    if host is not None:
        try:
            names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
            listed = [str(n.value) for n in names]
        except x509.ExtensionNotFound:
            listed = []
        if host not in listed:
            errors.append(f"{identity.certificate}: names hosts {listed}, not {host!r}")
    return errors
