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
    if args.no_rerun:
        return 0
    report = audit(cert, vf, progress=args.progress, exact=args.exact)
    print(report.summary())
    if not report.matches:
        print(f"hjr audit: {cert_path} is not reproduced", file=sys.stderr)
    return 0 if report.matches else 1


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
                   help="only check integrity, signature and binding")
    p.add_argument("--exact", action="store_true",
                   help="require bit-identical levels too (the same kernels: the issuing "
                        "machine's CPU family and MKL code path); default: counts exactly, levels "
                        "to 1e-5 (1 + |level|)")
    p.add_argument("--device", default="cpu", help="torch device of the re-run (default cpu)")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: auto)")
    add_progress_arguments(p)
    p.set_defaults(func=_cmd_audit)
