"""A lab's deploy PKI: a CA, the rig's TLS server certificate, deployer/monitor client certificates
and Ed25519 artifact-signing keys, all made with ``cryptography`` so no ``openssl`` CLI is needed.

Why two kinds of keys: TLS client certificates decide *who may reach* the rig's deploy key (Zenoh
mutual TLS + access control matches on the certificate's common name), while the Ed25519 key signs
*the artifact itself*, so a controller stays attributable and tamper-evident wherever it travels
(audit log, recording, a copy on a laptop). Losing one does not give away the other.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec, ed448, ed25519, rsa
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from core.errors import ConfigError

_PEM = serialization.Encoding.PEM
_PKCS8 = serialization.PrivateFormat.PKCS8
_NOENC = serialization.NoEncryption()


@dataclass(frozen=True)
class Issued:
    """A certificate and its private key, written as PEM files."""

    cert: Path
    key: Path


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "quakeloop lab"),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _write_key(key: ec.EllipticCurvePrivateKey | ed25519.Ed25519PrivateKey, path: Path) -> None:
    """Created 0600 by open() itself: a key written first and chmod'ed after is readable by others in between.

    O_EXCL refuses to reuse an existing file (its mode and owner could be anyone's); O_NOFOLLOW refuses a
    planted symlink. Replacing a key is an explicit act: delete the old one first.
    """
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0)
    try:
        fd = os.open(path, flags, 0o600)
    except FileExistsError:
        raise ConfigError(f"{path} already exists; private keys are never overwritten: delete it first "
                          "(or write the PKI to a new directory)") from None
    with os.fdopen(fd, "wb") as fh:
        fh.write(key.private_bytes(_PEM, _PKCS8, _NOENC))


def make_ca(out: Path, cn: str = "quakeloop-lab-ca", days: int = 3650) -> Issued:
    """A self-signed CA (EC P-256) that signs the rig's and the deployers' TLS certificates."""
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    cert = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(_name(cn))
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False,
                                         encipher_only=False, decipher_only=False), critical=True)
            .sign(key, hashes.SHA256()))
    issued = Issued(out / "ca.pem", out / "ca.key")
    issued.cert.write_bytes(cert.public_bytes(_PEM))
    _write_key(key, issued.key)
    return issued


def issue(ca: Issued, out: Path, stem: str, cn: str, *, server: bool, hosts: tuple[str, ...] = (),
          days: int = 825) -> Issued:
    """A leaf certificate signed by ca: a server one (SANs = hosts) for the rig, a client one otherwise."""
    ca_cert = x509.load_pem_x509_certificate(ca.cert.read_bytes())
    ca_key = serialization.load_pem_private_key(ca.key.read_bytes(), None)
    # the CA keys the lab PKI makes (EC) and the other usual signing kinds; e.g. an X25519 key cannot sign
    if not isinstance(ca_key, ec.EllipticCurvePrivateKey | rsa.RSAPrivateKey | ed25519.Ed25519PrivateKey
                      | ed448.Ed448PrivateKey):
        raise ConfigError(f"{ca.key}: not a key that can sign certificates; make the lab PKI with "
                          "scripts/make_rig_pki.py")
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    sans: list[x509.GeneralName] = []
    for host in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            sans.append(x509.DNSName(host))
    usage = ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH
    builder = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(ca_cert.subject)
               .public_key(key.public_key()).serial_number(x509.random_serial_number())
               .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
               .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
               .add_extension(x509.ExtendedKeyUsage([usage]), critical=False))
    if sans:
        builder = builder.add_extension(x509.SubjectAlternativeName(sans), critical=False)
    cert = builder.sign(ca_key, hashes.SHA256())
    issued = Issued(out / f"{stem}.pem", out / f"{stem}.key")
    issued.cert.write_bytes(cert.public_bytes(_PEM))
    _write_key(key, issued.key)
    return issued


def make_signing_key(out: Path, stem: str) -> tuple[Path, Path]:
    """An Ed25519 artifact-signing key pair: (private PEM, public PEM)."""
    key = ed25519.Ed25519PrivateKey.generate()
    priv, pub = out / f"{stem}.ed25519.key", out / f"{stem}.ed25519.pub"
    _write_key(key, priv)
    pub.write_bytes(key.public_key().public_bytes(_PEM, serialization.PublicFormat.SubjectPublicKeyInfo))
    return priv, pub


def make_lab_pki(out: Path, rig_hosts: tuple[str, ...] = ("127.0.0.1", "localhost"),
                 deployers: tuple[str, ...] = ("deployer",), monitors: tuple[str, ...] = ("monitor",)) -> dict:
    """Everything a lab needs, in out/: CA, rig server cert, client certs, Ed25519 keys per deployer.

    Returns a dict of the paths (what ``scripts/make_rig_pki.py`` prints), keyed by role.
    """
    out.mkdir(parents=True, exist_ok=True)
    ca = make_ca(out)
    rig = issue(ca, out, "rig", "quakeloop-rig", server=True, hosts=rig_hosts)
    paths: dict = {"ca": str(ca.cert), "ca_key": str(ca.key), "rig_cert": str(rig.cert), "rig_key": str(rig.key),
                   "deployers": {}, "monitors": {}}
    for name in deployers:
        tls = issue(ca, out, name, name, server=False)
        priv, pub = make_signing_key(out, name)
        paths["deployers"][name] = {"cert": str(tls.cert), "key": str(tls.key), "signing_key": str(priv),
                                    "signing_pub": str(pub)}
    for name in monitors:
        tls = issue(ca, out, name, name, server=False)
        paths["monitors"][name] = {"cert": str(tls.cert), "key": str(tls.key)}
    return paths
