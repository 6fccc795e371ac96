"""``quakeloop deploy | rollback | status`` (and ``deploy-to-rig``): the deploying machine's commands.

``deploy FILE --rig RIG.toml``: validate the controller against the rig (inputs/outputs/units/ranges,
NaN, rules), compile it and measure its worst-case evaluation time against the tick budget, run the
pre-flight simulation (J1-J4 on El Centro 100 gal vs passive-off), then - unless ``--dry-run`` - sign
the artifact (Ed25519, ``--key``) and send it to the running rig over Zenoh (mutual TLS), printing
the ack: hash and the tick at which it took effect. ``--shadow`` runs it alongside without applying.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from core.cli_common import Parser, add_output_options, split_hint
from core.errors import ConfigError, DeployRejected, FISFileError, UsageError
from core.textfile import MAX_FIS_BYTES, read_text, read_toml


def load_rig_config(path: str) -> tuple[object, dict, Path]:
    """(rig, [deploy] dict, directory of the rig file): the CAN engineer's loader when it exists."""
    p = Path(path)
    if not p.exists():
        raise UsageError(f"--rig {path}: no such file; give the rig config, e.g. configs/rig.toml")
    try:
        from drivers.rig_config import load_rig  # type: ignore[import-not-found]
    except ImportError:
        load_rig = None
    if load_rig is not None:
        rig = load_rig(p)
        deploy = getattr(rig, "deploy", None)
    else:
        rig = read_toml(p, "rig config")
        deploy = rig.get("deploy")
    if not isinstance(deploy, dict):
        raise ConfigError(f"{p}: no [deploy] section; see runtime/deploy/zenoh_config.py for its keys")
    return rig, deploy, p.resolve().parent


#: what a deploy cannot carry: the baseline laws run by name (``quakeloop run --controller NAME``), not as artifacts
BASELINE_LAWS = ("clipped-optimal", "skyhook", "lyapunov")


def load_fis_file(path: str) -> dict:
    p = Path(path)
    if path in BASELINE_LAWS or p.suffix == ".toml":
        raise DeployRejected(f"{path}: deploy sends FIS files only (.fis.json, .fis); a baseline law "
                             f"({', '.join(BASELINE_LAWS)} or a law .toml) has no artifact kind: start the run with "
                             f"it instead, `quakeloop run --controller {path}`")
    if not p.exists():
        raise UsageError(f"controller file {path}: no such file")
    if p.suffix == ".fis":  # MATLAB file: the artifact carries the engine's JSON document of it
        import fis
        from fis.json_format import to_dict

        return to_dict(fis.load(p))
    text = read_text(p, "controller file", FISFileError, MAX_FIS_BYTES)  # a directory, huge, not UTF-8: one line
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise DeployRejected(f"{path}: not valid JSON ({exc})") from None
    except (RecursionError, ValueError):  # nested too deeply, or an integer of thousands of digits
        raise DeployRejected(f"{path}: not a FIS JSON document (nested too deeply or a number too long)") from None
    return data


def _parser(cmd: str) -> argparse.ArgumentParser:
    ap = Parser(prog=f"quakeloop {cmd}")
    if cmd == "deploy":
        ap.add_argument("file", help="controller FIS (.json, or MATLAB .fis with the FIS engine)")
        ap.add_argument("--dry-run", action="store_true", help="validate, time and pre-flight only; send nothing")
        ap.add_argument("--shadow", action="store_true", help="run it on live data without applying its commands")
        ap.add_argument("--no-preflight", action="store_true", help="skip the pre-flight simulation")
    if cmd == "rollback":
        ap.add_argument("--expect-hash", help="refuse unless the previous controller has this hash")
    ap.add_argument("--rig", required=True, help="rig config with a [deploy] section (configs/rig.toml)")
    ap.add_argument("--key", help="Ed25519 signing key (default: [deploy.client] signing_key)")
    ap.add_argument("--cert", help="TLS client certificate (default: [deploy.client] cert)")
    ap.add_argument("--cert-key", help="its private key (default: [deploy.client] key)")
    ap.add_argument("--endpoint", help="the rig's Zenoh endpoint (default: [deploy] endpoint)")
    ap.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for the rig's ack")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    add_output_options(ap)
    return ap


def _emit(args: argparse.Namespace, obj: dict, text: str) -> None:
    if args.json and obj.get("error") and "hint" not in obj:  # a refusal reads like every other JSON error
        obj = {**obj, "hint": split_hint(str(obj["error"]), args.command)[1]}
    print(json.dumps(obj, indent=None, default=str) if args.json else text)


def _client(args: argparse.Namespace, cfg: object, rig_name: str):  # noqa: ANN202
    from runtime.deploy.client import DeployClient

    cert = args.cert or cfg.client.get("cert")  # type: ignore[attr-defined]
    cert_key = args.cert_key or cfg.client.get("key")  # type: ignore[attr-defined]
    return DeployClient(args.endpoint or cfg.endpoint, rig_name, cfg.ca, cert, cert_key,  # type: ignore
                        timeout_s=args.timeout)


def _signing_key(args: argparse.Namespace, cfg: object) -> object:
    from runtime.deploy.signing import load_private_key

    path = args.key or cfg.client.get("signing_key")  # type: ignore[attr-defined]
    if not path:
        raise UsageError("no signing key: pass --key KEYFILE (Ed25519 PEM) or set [deploy.client] signing_key")
    return load_private_key(path)


def _validation_text(verdict_compat: dict) -> str:
    t, pre = verdict_compat["timing"], verdict_compat.get("preflight")
    lines = [f"  fits rig {verdict_compat['rig']!r}: inputs {verdict_compat['inputs']} -> outputs "
             f"{verdict_compat['outputs']} (0..{verdict_compat['v_max_V']} V)",
             f"  evaluation: max {t['max_us']:.1f} us, p99 {t['p99_us']:.1f} us over {t['n_inputs']} inputs "
             f"(budget {t['budget_us']:.0f} us)"]
    if pre:
        lines.append(f"  pre-flight {pre['system']} / {pre['record']} {pre['pga_gal']:g} gal vs passive-off: "
                     f"J1 {pre['J1']:.3f}  J2 {pre['J2']:.3f}  J3 {pre['J3']:.3f}  J4 {pre['J4']:.3f}  "
                     f"(peak drift {pre['peak_drift_m'] * 1e3:.1f} mm)")
    return "\n".join(lines)


def cmd_deploy(args: argparse.Namespace) -> int:
    from runtime.deploy.artifact import content_hash
    from runtime.deploy.validation import rig_facts, validate
    from runtime.deploy.zenoh_config import DeployConfig

    rig, section, base = load_rig_config(args.rig)
    # a dry run sends nothing: the rig's facts are all it needs, not an endpoint, a CA or keys
    cfg = DeployConfig.from_section(section, base, need_server=False, need_endpoint=not args.dry_run)
    facts = rig_facts(rig, section)
    fis = load_fis_file(args.file)
    try:
        verdict = validate(fis, facts, run_preflight=not args.no_preflight)
    except DeployRejected as exc:
        _emit(args, {"ok": False, "stage": "validation", "error": str(exc)}, f"REJECTED {args.file}: {exc}")
        return 1
    compat = verdict.compat(facts)
    digest = content_hash(fis)
    if args.dry_run:
        _emit(args, {"ok": True, "dry_run": True, "hash": digest, "compat": compat},
              f"{args.file}: {digest} passed every check (dry run, nothing sent)\n{_validation_text(compat)}")
        return 0
    signing_key = _signing_key(args, cfg)
    with _client(args, cfg, facts.name) as client:
        ack = client.sign_and_deploy(fis, compat, signing_key, "shadow" if args.shadow else "swap")
    if not ack.get("ok"):
        _emit(args, {**ack, "stage": "rig"}, f"REJECTED by rig {facts.name!r}: {ack.get('error')}")
        return 1
    what = "shadowing" if args.shadow else "active"
    _emit(args, {**ack, "compat": compat},
          f"{args.file}: {ack['hash']} {what} on rig {facts.name!r} from tick {ack['tick']} "
          f"(previous {ack.get('previous_hash')}, round trip {ack['round_trip_ms']:.0f} ms)\n"
          + _validation_text(compat))
    return 0


def cmd_rollback(args: argparse.Namespace) -> int:
    from runtime.deploy.validation import rig_facts
    from runtime.deploy.zenoh_config import DeployConfig

    rig, section, base = load_rig_config(args.rig)
    cfg = DeployConfig.from_section(section, base, need_server=False)
    facts = rig_facts(rig, section)
    with _client(args, cfg, facts.name) as client:
        ack = client.rollback(_signing_key(args, cfg), args.expect_hash)
    if not ack.get("ok"):
        _emit(args, ack, f"REJECTED by rig {facts.name!r}: {ack.get('error')}")
        return 1
    _emit(args, ack, f"rig {facts.name!r}: rolled back to {ack['hash']} from tick {ack['tick']} "
                     f"(was {ack['previous_hash']})")
    return 0


def cmd_status(args: argparse.Namespace) -> int:
    from runtime.deploy.validation import rig_facts
    from runtime.deploy.zenoh_config import DeployConfig

    rig, section, base = load_rig_config(args.rig)
    cfg = DeployConfig.from_section(section, base, need_server=False)
    facts = rig_facts(rig, section)
    with _client(args, cfg, facts.name) as client:
        st = client.status()
    _emit(args, st, status_text(st))
    return 0


def status_text(st: dict) -> str:
    """The status reply for a person: controller and hash, safe state and faults, timing."""
    ctl, prev = st.get("controller") or {}, st.get("previous") or {}
    rt = st.get("runtime") or {}
    lines = [f"rig {st.get('rig')!r}: controller {ctl.get('name')!r} {ctl.get('hash') or '(built-in)'}"
             f" deployed by {ctl.get('deployed_by')} at {ctl.get('deployed_at')}",
             f"  previous {prev.get('hash') or '-'}; shadow {(st.get('shadow') or {}).get('hash') or '-'}; "
             f"swaps {st.get('swaps')} (last at tick {st.get('last_swap_tick')})",
             f"  deploys {st.get('deploy')}; sequence {st.get('sequence')}"]
    if "timing" in rt:  # the HIL loop's snapshot
        t, guard, faults = rt["timing"], rt.get("guard", {}), rt.get("faults", {})
        late = t.get("lateness_us", {})
        lines += [f"  tick {rt.get('tick')} running={rt.get('running')}: overruns {t.get('overruns')}, lateness p99 "
                  f"{late.get('p99', float('nan')):.0f} us max {late.get('max', float('nan')):.0f} us",
                  f"  safe state: {json.dumps(guard, default=str)}",
                  f"  faults: {json.dumps({k: v for k, v in faults.items() if v}, default=str)}"]
    else:
        lines.append(f"  runtime {json.dumps(rt, default=str)}")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in ("deploy", "rollback", "status"):
        raise UsageError("runtime.cli_deploy.main expects deploy, rollback or status first")
    args = _parser(argv[0]).parse_args(argv[1:])
    args.command = argv[0]
    handler = {"deploy": cmd_deploy, "rollback": cmd_rollback, "status": cmd_status}[argv[0]]
    try:
        return handler(args)
    except DeployRejected as exc:
        _emit(args, {"ok": False, "error": str(exc)}, f"REJECTED: {exc}")
        return 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
