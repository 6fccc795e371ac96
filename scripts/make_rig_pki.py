"""Make a lab's deploy PKI and signing keys into a directory.

    python scripts/make_rig_pki.py OUT_DIR [--host 127.0.0.1 --host rig.lab] [--deployer NAME ...] [--monitor NAME ...]

Writes ca.pem/ca.key (keep ca.key offline), rig.pem/rig.key (the rig's TLS server certificate, SANs
= --host), NAME.pem/NAME.key (TLS client certificate, CN = NAME: map it in [deploy.deployers] or list it in
[deploy] monitors) and, per deployer, NAME.ed25519.key/.pub (artifact signing; the .pub is what
[deploy.deployers] NAME = ... names on the rig, the .key stays with the deployer). Prints the paths as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from runtime.deploy.pki import make_lab_pki  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="make_rig_pki.py", description=__doc__.splitlines()[0])
    ap.add_argument("out", help="directory to write into (created)")
    ap.add_argument("--host", action="append", help="rig host name or IP for its certificate (repeatable)")
    ap.add_argument("--deployer", action="append", help="deployer name (TLS CN + signing key; repeatable)")
    ap.add_argument("--monitor", action="append", help="monitor name (TLS CN, status/telemetry only)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    if (out / "ca.key").exists():
        print(f"make_rig_pki.py: {out}/ca.key exists; refusing to overwrite a lab CA", file=sys.stderr)
        return 2
    paths = make_lab_pki(out, tuple(args.host or ("127.0.0.1", "localhost")), tuple(args.deployer or ("deployer",)),
                         tuple(args.monitor or ("monitor",)))
    print(json.dumps(paths, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
