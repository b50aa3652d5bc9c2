#!/usr/bin/env python3
"""Make a test certificate authority and the certificates of a secured Zenoh deployment.

The secure Zenoh configurations in ``deploy/zenoh/`` use TLS with mutual authentication: every
node proves who it is with a certificate signed by the deployment's CA, and the router's access
control policy grants rights by the certificate's common name (CN). This script writes, into
one directory (default ``out/certs``, git-ignored):

- ``ca.pem``, ``ca.key``: the deployment's CA (keep ``ca.key`` offline in production);
- ``router.pem``, ``router.key``: the router, valid for ``localhost``, ``127.0.0.1`` and ``::1``
  (add the names clients use to reach it with ``--router-name``/``--router-ip``);
- ``service``, ``controller``, ``viewer``, ``rogue``: client certificates (CN = the identity)
  signed by the CA; ``service``'s is also a server certificate with the router's names, for a
  service that is itself the meeting point (``deploy/zenoh/service-peer-secure.json5``).
  ``rogue`` is a valid certificate of an identity the policy grants nothing: the tests use it
  as a compromised or unknown machine that can authenticate;
- ``other-ca.pem`` and ``impostor.pem``/``.key``: a certificate that claims CN ``service`` but
  is signed by another CA (the wrong-credential case: the router must refuse it).

Keys are ECDSA P-256, PKCS#8 PEM, mode 0600. Test certificates only: a production CA lives on
an offline machine, and its keys never sit beside the configuration (deploy/README.md,
"Securing a deployment").

Usage: ``python tools/make_certs.py [OUT_DIR] [--days N] [--identity NAME ...]`` (``make certs``).
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import os
import sys
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

CLIENT_IDENTITIES = ("service", "controller", "viewer", "rogue")
LISTENING_IDENTITIES = ("service",)
ROUTER_NAMES = ("localhost",)
ROUTER_IPS = ("127.0.0.1", "::1")


def _name(cn: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "solenoid test deployment"),
            x509.NameAttribute(NameOID.COMMON_NAME, cn),
        ]
    )


def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _builder(subject: x509.Name, issuer: x509.Name, key, days: int) -> x509.CertificateBuilder:
    now = dt.datetime.now(dt.UTC)
    # Back-dated a little so that a clock a few minutes behind does not reject a fresh certificate.
    return (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(issuer)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
    )


def make_ca(cn: str, days: int) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    key = _key()
    cert = (
        _builder(_name(cn), _name(cn), key, days)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=True,
                crl_sign=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .sign(key, hashes.SHA256())
    )
    return cert, key


def make_leaf(
    cn: str,
    ca_cert: x509.Certificate,
    ca_key,
    days: int,
    *,
    server: bool,
    dns_names: tuple[str, ...] = (),
    ips: tuple[str, ...] = (),
):
    """A certificate for ``cn`` signed by the CA: a client one, or (``server``) also a server one.

    A router both accepts connections (server) and may open them to other routers (client), so a
    server certificate carries both usages; a client certificate only ``clientAuth``. The CN is
    what the router's access control policy matches (``cert_common_names``).
    """
    key = _key()
    usages = [ExtendedKeyUsageOID.CLIENT_AUTH] + ([ExtendedKeyUsageOID.SERVER_AUTH] if server else [])
    b = (
        _builder(_name(cn), ca_cert.subject, key, days)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=False,
                crl_sign=False,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
    )
    sans: list[x509.GeneralName] = [x509.DNSName(n) for n in dns_names]
    sans += [x509.IPAddress(ipaddress.ip_address(a)) for a in ips]
    if sans:
        b = b.add_extension(x509.SubjectAlternativeName(sans), critical=False)
    return b.sign(ca_key, hashes.SHA256()), key


def _write(out: Path, stem: str, cert: x509.Certificate, key=None) -> None:
    (out / f"{stem}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    if key is not None:
        path = out / f"{stem}.key"
        # Created 0600 from the start: a private key is never world-readable, not even briefly.
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "wb") as fh:
            fh.write(
                key.private_bytes(
                    serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
                )
            )
        os.chmod(path, 0o600)


def make_all(
    out: Path,
    *,
    days: int = 365,
    identities: tuple[str, ...] = CLIENT_IDENTITIES,
    router_names: tuple[str, ...] = ROUTER_NAMES,
    router_ips: tuple[str, ...] = ROUTER_IPS,
) -> Path:
    """Write the CA, the router's and every identity's certificate into ``out``; return ``out``."""
    if days <= 0:
        raise ValueError(f"days: must be > 0, got {days}")
    out.mkdir(parents=True, exist_ok=True)
    ca_cert, ca_key = make_ca("solenoid test CA", days)
    _write(out, "ca", ca_cert, ca_key)
    cert, key = make_leaf("router", ca_cert, ca_key, days, server=True, dns_names=router_names, ips=router_ips)
    _write(out, "router", cert, key)
    for ident in identities:
        # The service may itself be the meeting point (deploy/zenoh/service-peer-secure.json5):
        # it then needs a server certificate with the names clients connect to, as the router.
        listens = ident in LISTENING_IDENTITIES
        cert, key = make_leaf(
            ident,
            ca_cert,
            ca_key,
            days,
            server=listens,
            dns_names=router_names if listens else (),
            ips=router_ips if listens else (),
        )
        _write(out, ident, cert, key)
    # The wrong-credential case: the right name from the wrong authority.
    other_cert, other_key = make_ca("some other CA", days)
    _write(out, "other-ca", other_cert)
    cert, key = make_leaf("service", other_cert, other_key, days, server=False)
    _write(out, "impostor", cert, key)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", nargs="?", default="out/certs", help="output directory (default: out/certs)")
    ap.add_argument("--days", type=int, default=365, help="validity of every certificate, days (default 365)")
    ap.add_argument(
        "--identity",
        action="append",
        default=None,
        metavar="NAME",
        help=f"a client identity (repeatable; default: {', '.join(CLIENT_IDENTITIES)})",
    )
    ap.add_argument(
        "--router-name",
        action="append",
        default=None,
        metavar="DNS",
        help="a DNS name of the router (repeatable; default: localhost)",
    )
    ap.add_argument(
        "--router-ip",
        action="append",
        default=None,
        metavar="IP",
        help="an IP address of the router (repeatable; default: 127.0.0.1 and ::1)",
    )
    a = ap.parse_args(argv)
    try:
        out = make_all(
            Path(a.out),
            days=a.days,
            identities=tuple(a.identity or CLIENT_IDENTITIES),
            router_names=tuple(a.router_name or ROUTER_NAMES),
            router_ips=tuple(a.router_ip or ROUTER_IPS),
        )
    except (ValueError, OSError) as err:
        print(f"make_certs: {err}", file=sys.stderr)
        return 2
    print(f"test CA and certificates written to {out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
