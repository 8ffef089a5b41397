"""``hjr audit``: check a certificate and re-run the verification it records.

    hjr audit CERT.json --model MODEL [--public-key KEY.pub.pem] [--no-rerun]
    hjr audit dubins3d-avoid            # a shipped model: its certificate, model and project key

First the certificate's integrity (an edited field is named), its signature (against
``--public-key``; for shipped certificates the project's key) and its binding to ``MODEL``; then
the recorded run (seed, N, k, M, shard size, rollout settings, dtype, device) is repeated.

On any machine, the status, N and every iteration's sample and failure count (and the dt check's
flag counts) must agree exactly, and delta-hat and every level up to float32 rounding:
|a - b| <= 1e-5 (1 + |a|), reported as "passed up to float rounding" with the largest difference.
Levels are float32 network values, and another CPU type or MKL code path (MKL_CBWR) rounds their
last bits differently; no BLAS promises the same bits there.

--exact also demands delta-hat and every level bit for bit: what the same kernels reproduce (the
issuing machine, or the same CPU family, MKL version and code path).

Then the band file (a shipped model's ``<name>.band.json``, or ``--band FILE``): its integrity,
signature and binding to the certificate and the model; and, where it records the filter's
episode-long statement (``episode``), that the default filter is still built as recorded (level,
margin, plan checks, pace: what backs the statement) and, unless --no-rerun, that the recorded
episodes re-run to the same counts (failures, rescues, unsafe plans, restarts, interventions),
exactly.

Exit 0 when everything agrees, 1 when the re-run differs, 2 when the certificate is refused.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hjr.commands import add_command, add_progress_arguments
from hjr.errors import CLIError
from hjr.loading import add_system_arguments, load_model, shipped_certificate, system_from_args


def _cmd_audit(args: argparse.Namespace) -> int:
    from hj_envs.cpu import set_threads
    from safety_filter.trust.certificate import read_certificate
    from safety_filter.verification.audit import audit

    set_threads(args.threads)
    cert_path, model, key = args.certificate, args.model, args.public_key
    shipped = shipped_certificate(cert_path)
    if shipped is not None:  # a shipped name: its own certificate, weights and the project key
        model = model or cert_path
        cert_path, key = str(shipped), key or "project"
    elif not Path(cert_path).is_file():
        raise CLIError(f"no such certificate file: {cert_path}")
    if model is None:
        raise CLIError("--model is required (the model the certificate was issued for)")
    vf = load_model(model, args.device, system_from_args(args))
    cert = read_certificate(cert_path, vf, public_key=key)
    print(f"{cert_path}: integrity intact"
          + (", signature valid" if key else " (signature not checked: no --public-key)")
          + f", bound to {model}")
    ok = True
    if not args.no_rerun:
        report = audit(cert, vf, progress=args.progress, exact=args.exact)
        print(report.summary())
        if not report.matches:
            print(f"hjr audit: {cert_path} is not reproduced", file=sys.stderr)
        ok = report.matches
    return 0 if _audit_band(args, cert, cert_path, vf, key) and ok else 1


def _audit_band(args: argparse.Namespace, cert: dict, cert_path: str, vf, key) -> bool:
    """Check the band file beside the certificate (or ``--band``) and replay its episode-long
    record; True when it agrees (or there is none)."""
    from safety_filter.evaluation.promise import audit_episode_promise
    from safety_filter.verification.band import band_path, load_band

    path = Path(args.band) if args.band else band_path(cert_path)
    if not path.is_file():
        if args.band:
            raise CLIError(f"no such band file: {args.band}")
        print(f"{path}: no band file")
        return True
    try:
        record = load_band(path, cert, vf, public_key=key or None)
    except ValueError as e:
        raise CLIError(str(e)) from None
    print(f"{path}: integrity intact, signature {'valid' if key else 'not checked'}, bound to "
          f"the certificate (filter level {record['band']['filter_delta']:.6g})")
    episode = record.get("episode")
    if episode is None:
        print(f"{path}: no episode-long record")
        return True
    print(f"episode-long statement ({episode['backing']}): "
          + ("checking the default filter's settings" if args.no_rerun
             else f"re-running {episode['evidence']['episodes']} episodes per agent"), flush=True)
    diffs = audit_episode_promise(episode, vf, cert, rerun=not args.no_rerun, exact=args.exact)
    if diffs:
        for d in diffs:
            print(f"  {d}")
        print(f"hjr audit: {path}: the episode-long record is not reproduced", file=sys.stderr)
        return False
    rows = episode["evidence"]["agents"]
    print("episode-long record reproduced: " + "; ".join(
        f"{k} {r['failures']}/{r['episodes']} failures, {r['rescues']} rescues"
        for k, r in rows.items()) if not args.no_rerun else
        "episode-long record: the default filter is built as recorded")
    return True


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "audit", description=__doc__,
                    formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("certificate", metavar="CERT",
                   help="certificate JSON, or a shipped model name (its shipped certificate)")
    p.add_argument("--model", default=None,
                   help="the model it was issued for (shipped name, run directory or file)")
    add_system_arguments(p)
    p.add_argument("--public-key", default=None, metavar="KEY.pub.pem",
                   help="require a signature by this Ed25519 public key ('project': the "
                        "shipped project key)")
    p.add_argument("--no-rerun", action="store_true",
                   help="only check integrity, signature and binding (and the band file's "
                        "recorded filter settings)")
    p.add_argument("--band", default=None, metavar="BAND.json",
                   help="the band file to check (default: <certificate>.band.json beside it)")
    p.add_argument("--exact", action="store_true",
                   help="require bit-identical levels too (the same kernels: the issuing "
                        "machine's CPU family and MKL code path); default: counts exactly, levels "
                        "to 1e-5 (1 + |level|)")
    p.add_argument("--device", default="cpu", help="torch device of the re-run (default cpu)")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: auto)")
    add_progress_arguments(p)
    p.set_defaults(func=_cmd_audit)
