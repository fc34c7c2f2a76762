"""The swarm's TLS certificates: a CA of its own and one certificate per member, for Zenoh's mutual TLS.

``rsdfm keygen`` writes, beside the signing keys:

- ``DIR/ca.pem``: the swarm's CA certificate (every member trusts it, and it alone);
- ``DIR/ca.key``: the CA's private key (0600): it issues certificates, it never leaves the machine that
  made the keys;
- ``DIR/<member>.pem`` and ``DIR/<member>.tls.key`` (0600) for ``uav_1`` … ``uav_N`` and ``recorder``: the
  member's certificate, issued by the CA for ``127.0.0.1`` (the swarm listens there only), and its key.

Keys are ECDSA P-256, certificates X.509 v3 valid for a year, made with the ``cryptography`` package
(OpenSSL underneath). With ``--transport tls`` every process listens on ``tls/127.0.0.1:<port>``,
presents its certificate and requires the other side's to be issued by the swarm's CA: a peer without
one cannot connect, so it can neither publish nor subscribe, nor read what travels (encrypted).
"""

from __future__ import annotations

import datetime
import ipaddress
import os
from collections.abc import Iterable
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from rsdfm.errors import UsageError
from rsdfm.swarm.network import LOOPBACK, member_name

#: How long a certificate is valid.
VALIDITY = datetime.timedelta(days=365)


def _private(path: Path, data: bytes) -> None:
    """``data`` into a new file of mode 0600, created so in one step."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as file:
        file.write(data)


def _pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def write_certificates(directory: Path, members: Iterable[int]) -> None:
    """A fresh CA and a certificate per member into ``directory`` (which exists).

    Raises:
        UsageError: a certificate file exists there already (never overwritten).
    """
    members = list(members)
    names = ["ca.pem", "ca.key"] + [
        f"{member_name(m)}{suffix}" for m in members for suffix in (".pem", ".tls.key")
    ]
    existing = [str(directory / name) for name in names if (directory / name).exists()]
    if existing:
        raise UsageError(f"{existing[0]} already exists; certificates are never overwritten")
    now = datetime.datetime.now(datetime.UTC)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "rsdfm swarm CA")])
    ca = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now)
        .not_valid_after(now + VALIDITY)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(False, False, False, False, False, True, True, False, False), critical=True
        )
        .sign(ca_key, hashes.SHA256())
    )
    _private(directory / "ca.key", _pem(ca_key))
    (directory / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    for member in members:
        key = ec.generate_private_key(ec.SECP256R1())
        name = member_name(member)
        certificate = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"rsdfm {name}")]))
            .issuer_name(ca_name)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now)
            .not_valid_after(now + VALIDITY)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(
                x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address(LOOPBACK))]), False
            )
            .add_extension(
                x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                False,
            )
            .sign(ca_key, hashes.SHA256())
        )
        _private(directory / f"{name}.tls.key", _pem(key))
        (directory / f"{name}.pem").write_bytes(certificate.public_bytes(serialization.Encoding.PEM))
