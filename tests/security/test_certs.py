"""tools/make_certs.py (make certs): the test CA and certificates the secure configs name.

Judged with the cryptography package's own verification, not by re-reading what was written:
each certificate must chain to the CA that is supposed to have signed it, carry its identity as
CN, and the router's must be valid for the names clients connect to.
"""

from __future__ import annotations

import stat
import subprocess
import sys
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.serialization import load_pem_private_key
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

REPO = Path(__file__).resolve().parents[2]


def load(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def signed_by(cert: x509.Certificate, ca: x509.Certificate) -> bool:
    try:
        cert.verify_directly_issued_by(ca)
        return True
    except (InvalidSignature, ValueError):  # ValueError: another issuer's name
        return False


@pytest.fixture(scope="module")
def out(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("certs")
    proc = subprocess.run(
        [sys.executable, str(REPO / "tools" / "make_certs.py"), str(out), "--days", "3"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    return out


def test_every_file_the_secure_configs_name_is_written(out):
    named = set()
    for f in (REPO / "deploy" / "zenoh").glob("*.json5"):
        for part in f.read_text().split('"'):
            if part.startswith("/etc/solenoid/certs/"):
                named.add(part.rsplit("/", 1)[1])
    assert named >= {"ca.pem", "router.pem", "router.key", "service.pem", "service.key"}, named
    assert not [n for n in named if not (out / n).is_file()]


@pytest.mark.parametrize("ident", ["router", "service", "controller", "viewer", "rogue"])
def test_identities_chain_to_the_ca(out, ident):
    cert = load(out / f"{ident}.pem")
    assert signed_by(cert, load(out / "ca.pem"))
    assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == ident
    eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert ExtendedKeyUsageOID.CLIENT_AUTH in eku
    key = out / f"{ident}.key"
    assert stat.S_IMODE(key.stat().st_mode) == 0o600
    priv = load_pem_private_key(key.read_bytes(), None)
    assert isinstance(priv, ec.EllipticCurvePrivateKey)
    assert priv.public_key().public_numbers() == cert.public_key().public_numbers()


@pytest.mark.parametrize("ident", ["router", "service"])
def test_listening_identities_are_server_certificates_for_loopback(out, ident):
    cert = load(out / f"{ident}.pem")
    assert ExtendedKeyUsageOID.SERVER_AUTH in cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "localhost" in san.get_values_for_type(x509.DNSName)
    assert {str(a) for a in san.get_values_for_type(x509.IPAddress)} >= {"127.0.0.1", "::1"}


def test_the_impostor_claims_service_from_another_ca(out):
    imp = load(out / "impostor.pem")
    assert imp.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "service"
    assert not signed_by(imp, load(out / "ca.pem"))
    assert signed_by(imp, load(out / "other-ca.pem"))
    assert not (out / "other-ca.key").exists(), "the other CA's key is of no use to anyone: not written"


def test_validity_is_as_asked(out):
    cert = load(out / "viewer.pem")
    days = (cert.not_valid_after_utc - cert.not_valid_before_utc).total_seconds() / 86400
    assert 3.0 <= days <= 3.01  # 3 days plus the 5 minutes of back-dating


def test_bad_days_is_an_error(tmp_path):
    proc = subprocess.run(
        [sys.executable, str(REPO / "tools" / "make_certs.py"), str(tmp_path), "--days", "0"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2 and "days" in proc.stderr
