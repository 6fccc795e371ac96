"""scripts/make_rig_pki.py: a lab's CA, rig and client certificates, Ed25519 keys; never overwrites a CA."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from cryptography import x509
from cryptography.x509.oid import NameOID

ROOT = Path(__file__).resolve().parents[2]


def test_make_rig_pki_writes_a_consistent_lab(tmp_path):
    out = tmp_path / "pki"
    cmd = [sys.executable, str(ROOT / "scripts" / "make_rig_pki.py"), str(out), "--host", "127.0.0.1",
           "--deployer", "alice", "--monitor", "screen"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    paths = json.loads(r.stdout)
    ca = x509.load_pem_x509_certificate(Path(paths["ca"]).read_bytes())
    rig = x509.load_pem_x509_certificate(Path(paths["rig_cert"]).read_bytes())
    alice = x509.load_pem_x509_certificate(Path(paths["deployers"]["alice"]["cert"]).read_bytes())
    assert rig.issuer == ca.subject and alice.issuer == ca.subject
    assert alice.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "alice"
    sans = rig.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "127.0.0.1" in [str(ip) for ip in sans.get_values_for_type(x509.IPAddress)]
    rig.verify_directly_issued_by(ca)
    assert Path(paths["deployers"]["alice"]["signing_pub"]).read_text().startswith("-----BEGIN PUBLIC KEY")
    assert oct(Path(paths["ca_key"]).stat().st_mode & 0o777) == "0o600"
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "refusing to overwrite" in again.stderr
