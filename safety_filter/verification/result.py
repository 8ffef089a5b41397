"""The outcome of a verification run: :class:`VerificationResult`, the content of a certificate,
and the guarantee it supports in words."""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch

from safety_filter.trust.certificate import (
    FIELDS,
    OPTIONAL_FIELDS,
    SCHEMA,
    SCHEMA_VERSION,
    decode,
    read_certificate,
    seal,
    write_json_atomic,
)
from safety_filter.verification.sampling import _values, level_mask

__all__ = ["VerificationResult", "load_certificate", "record_to_result", "result_to_dict",
           "write_certificate"]


def _fmt(v: float) -> str:
    return f"{v:.6g}"


@dataclass
class VerificationResult:
    """The outcome of :func:`verify` (and the content of a certificate).

    Attributes:
        delta: ``delta_hat``; the recovered set is ``{V(x, T) > delta}`` (reach: ``<``). When not
            converged it is the algorithm's last update, which carries **no** guarantee.
        converged: an iteration found at most ``robust_k`` failures (``certified`` iff True).
        status: ``"converged"``, ``"not_converged"`` or ``"empty"`` (level set numerically empty).
        history: per iteration: level tested, samples, failures, next delta, candidates drawn,
            acceptance rate, state-steps, seconds.
        confidence_bound: the bound on the run's error probability: ``M * P[Bin(N, eps) <= k]``
            (paper), ``M (P[Bin(N, eps_c) <= k] + P[Bin(N, eta) < c_max])`` (pilot).
        method: ``"paper"`` (Algorithm 1 as published) or ``"pilot"`` (levels located by pilot
            tests, one confirming test; :mod:`safety_filter.verification.algorithm`). Older certificates
            without the field are ``"paper"``.
        confirm: pilot method: the plan (``n``, ``confirm_epsilon``, ``slack``, ``max_between``,
            ``tests``, ``pilot_samples``) and the last confirming test (``level`` tested,
            ``failures``, ``scenario_level``, ``between``, ``accepted``); None for ``"paper"``.
        band: the band certificate (:func:`safety_filter.verification.band.certify_band`), or None.
        fallback: when not converged, the guarantee that the last *tested* level does carry: its
            failure fraction is at most the one-sided Clopper-Pearson bound at confidence ``1 - beta``.
        dt_check: halving-dt comparison on a subsample (of the domain by default).
    """

    delta: float
    converged: bool
    status: str
    epsilon: float
    beta: float
    n_samples: int
    sample_method: str
    robust_k: int
    max_iterations: int
    seed: int
    shard_size: int
    rollout: dict
    history: list[dict]
    confidence_bound: float
    final_failures: int | None
    fallback: dict | None
    dt_check: dict | None
    mode: str
    horizon: float
    system_spec: dict
    value_fingerprint: dict
    elapsed_s: float
    executor: str = "local"
    method: str = "paper"
    confirm: dict | None = None
    band: dict | None = None
    extra: dict = field(default_factory=dict)

    @property
    def certified(self) -> bool:
        """True only for a converged run (non-convergence is never a guarantee)."""
        return self.converged and self.status == "converged"

    @property
    def iterations(self) -> int:
        return len(self.history)

    def _exit_note(self) -> str:
        """``" (its bounds on px, py)"`` when the system's exit dimensions are fewer than its
        non-periodic ones (the rocket's velocity and rate bounds are not exits); else ``""``."""
        try:
            from hj_envs.systems import system_from_spec  # noqa: PLC0415

            system = system_from_spec(self.system_spec)
        except (ValueError, KeyError, TypeError):
            return ""
        if tuple(system.exit_dims) == system.bounded_dims:
            return ""
        return f" (its bounds on {', '.join(system.state_names[i] for i in system.exit_dims)})"

    @property
    def adversary(self) -> dict | None:
        """The disturbance the rollouts played, for a system with a disturbance input (None
        without one): the family's members and settings
        (:meth:`~safety_filter.verification.rollout.RolloutConfig.adversary`), as a certificate
        records it. A state counts as failing if it fails against any member."""
        try:
            from hj_envs.systems import system_from_spec  # noqa: PLC0415

            system = system_from_spec(self.system_spec)
        except (ValueError, KeyError, TypeError):
            return None
        if system.disturbance_set is None:
            return None
        from safety_filter.verification.rollout import RolloutConfig  # noqa: PLC0415

        return RolloutConfig.from_record(dict(self.rollout)).adversary()

    def _adversary_note(self) -> str:
        """The disturbance clause of the guarantee (empty without a disturbance input)."""
        adv = self.adversary
        if adv is None:
            return ""
        parts = ["the disturbance's best response to the learned value"]
        if "random" in adv:
            r = adv["random"]
            parts.append(f"{r['signals']} random bang-bang signals (period {r['period']:g} s)")
        if "falsifier" in adv:
            f = adv["falsifier"]
            parts.append(f"a cross-entropy falsifier ({f['iterations']} iterations of "
                         f"{f['samples']} sequences of {f['pieces']} pieces per state)")
        seed = f" (seed {adv['seed']})" if len(parts) > 1 else ""
        return (f", against every member of the adversary family: {'; '.join(parts)}{seed}; "
                "this is not a worst case over all disturbance signals")

    def _policy_note(self) -> str:
        """The stabiliser clause of the guarantee, for a system whose value policy hands over to
        a nominal controller (:mod:`hj_envs.policy`; empty otherwise)."""
        params = (self.system_spec or {}).get("params", {})
        level = params.get("nominal_level")
        if level is None:
            return ""
        rate = params.get("nominal_rate")
        gate = "" if rate is None else f" while it keeps dV/dt >= -{rate:g} (V - {level:g})"
        return (f" with the system's nominal stabiliser where V > {level:g}{gate} "
                "(hj_envs.policy)")

    def _domain_word(self) -> str:
        """``domain``; for one layout of a parameterised system the layout it is fixed at, and
        for a parameterised system's joint certificate the joint domain."""
        spec = self.system_spec or {}
        if str(spec.get("name", "")).endswith("/slice"):
            fixed = spec.get("params", {}).get("fixed", {})
            return "domain (" + ", ".join(f"{k} = {v:g}" for k, v in fixed.items()) + " fixed)"
        try:
            from hj_envs.systems import system_from_spec  # noqa: PLC0415

            names = system_from_spec(spec).param_names
        except (KeyError, TypeError, ValueError):
            names = ()
        if names:
            return f"joint domain of states and parameters ({', '.join(names)})"
        return "domain"

    @property
    def guarantee(self) -> str:
        """The statement this result supports, in words."""
        T = self.horizon
        dom = self._domain_word()
        if self.mode == "avoid":
            rec, bad = (f"{{x in {dom} : V(x, T={T:g}) > {_fmt(self.delta)}}}",
                        "enters the unsafe target within the horizon")
        else:
            rec, bad = (f"{{x in {dom} : V(x, T={T:g}) < {_fmt(self.delta)}}}",
                        "fails to reach the goal within the horizon"
                        + (" without leaving the domain" + self._exit_note()
                           if self.rollout.get("domain_exit") == "reach-fails" else ""))
        rollout_s = (f"{self.rollout['integrator']} integration, dt={self.rollout['dt']:g}")
        if self.certified:
            kk = ("no failure" if self.robust_k == 0 else
                  f"{self.final_failures} failures (at most k={self.robust_k} allowed)")
            dt_note = ""
            if self.dt_check and not self.dt_check["passed"]:
                d = self.dt_check
                dt_note = (f" WARNING: the dt check failed ({d['changed']} of {d['states']} "
                           f"failure flags changed at dt/2, tolerance {d['tolerance']:g}): the "
                           "statement is about the discretised rollouts and may not carry over to "
                           "the continuous-time system.")
            return (
                f"With probability at least 1 - {self.beta:g} over the verification samples, at "
                f"most a fraction {self.epsilon:g} (by volume) of the recovered "
                f"{'safe' if self.mode == 'avoid' else 'reach'} set {rec} {bad} under the "
                f"value-induced policy{self._policy_note()} ({rollout_s}){self._adversary_note()};"
                f" the states inside "
                f"it that truly lie "
                f"{'in the backward reachable tube' if self.mode == 'avoid' else 'outside the reach set'}"
                f" are among those. {self._basis(kk)}{self._band_note()}{dt_note}")
        if self.status == "empty":
            return ("NO GUARANTEE at the requested level: the level set to be tested is "
                    "numerically empty, so the recovered set is (treated as) empty.")
        fb = self.fallback or {}
        tail = ""
        if fb:
            tail = (f" The last tested level {_fmt(fb['level'])} (set "
                    f"{'V >' if self.mode == 'avoid' else 'V <'} {_fmt(fb['level'])}) showed "
                    f"{fb['failures']} failures in {fb['samples']} samples; its failure fraction is "
                    f"at most {fb['epsilon']:.3g} with confidence 1 - {self.beta:g} (one-sided "
                    f"Clopper-Pearson), a weaker certified level than epsilon={self.epsilon:g}.")
        return (f"NOT CONVERGED after {self.iterations} iterations: no (epsilon={self.epsilon:g}, "
                f"beta={self.beta:g}) guarantee holds for delta={_fmt(self.delta)}.{tail}")

    def _basis(self, kk: str) -> str:
        if self.method == "pilot" and self.confirm:
            c = self.confirm
            lv = _fmt(c["level"])
            most = "largest" if self.mode == "avoid" else "smallest"
            disc = "" if self.robust_k == 0 else f" after discarding k={self.robust_k}"
            sol = ("delta-hat is that level" if c["failures"] <= self.robust_k else
                   f"delta-hat is its scenario solution (the {most} failing value{disc})")
            vol = ""
            if c.get("max_between", 0) > 0:
                vol = (f" and P[Bin(N, eta={c['slack']:g}) < c_max={c['max_between']}] for more "
                       f"than eta of that set's volume between the tested level and delta-hat "
                       f"({c['between']} samples were)")
            n_p, n_f = c.get("pilot_samples", 0), c.get("focused_pilots", 0)
            return (f"Basis (method 'pilot': levels located by {c.get('pilots', 0)} pilot tests, "
                    f"{c.get('pilots', 0) - n_f} of {n_p} states uniform on the level set and "
                    f"{n_f} of {math.ceil(n_p / 4)} on the band just above the level, which only "
                    f"proposed levels and are not evidence): the confirming test drew "
                    f"N={self.n_samples} fresh i.i.d. states "
                    f"of the set at the tested level {lv} and saw {c['failures']} failures; "
                    f"{sol}. Exact binomial tails, P[Bin(N, eps_c={c['confirm_epsilon']:.6g}) <= "
                    f"{self.robust_k}] for a failing fraction above eps_c of the tested set"
                    f"{vol}, with a union bound over M={self.max_iterations} confirming tests, "
                    f"give error probability <= {self.confidence_bound:.3g} <= beta; outside that "
                    f"event the failing fraction of the recovered set is at most eps_c / (1 - eta)"
                    f" = {self.epsilon:g}.")
        bound = {"paper": "the paper's N bound (Theorem 1)", "exact": "the exact binomial tail",
                 "given": "a given N, checked against the exact binomial tail"}.get(
                     self.sample_method, self.sample_method)
        return (f"Basis (method 'paper', Algorithm 1 as published; N from {bound}): the final "
                f"iteration drew N={self.n_samples} i.i.d. states of that set and saw {kk}; "
                f"binomial tail with a union bound over M={self.max_iterations} iterations gives "
                f"error probability <= {self.confidence_bound:.3g} <= beta.")

    def _band_note(self) -> str:
        b = self.band
        if not b:
            return ""
        return " " + str(b.get("statement", ""))

    def recovered_mask(self, vf, x: torch.Tensor) -> torch.Tensor:
        """``[B, n] -> [B]`` bool: membership of the recovered set (all False unless certified)."""
        if not self.certified:
            return torch.zeros(x.shape[0], dtype=torch.bool, device=x.device)
        return level_mask(_values(vf, x, self.horizon), self.delta, self.mode)

    # ------------------------------------------------------------------ certificate
    def to_dict(self) -> dict:
        return result_to_dict(self)

    def to_json(self, path=None) -> str:
        """The certificate as JSON text; written atomically to ``path`` when given."""
        return write_certificate(self, path)

    def summary(self) -> str:
        what = "iterations" if self.method == "paper" else "tests"
        lines = [f"delta_hat = {_fmt(self.delta)}  ({self.status}, {self.iterations} {what}, "
                 f"N = {self.n_samples}, method {self.method}, {self.sample_method} bound, "
                 f"k = {self.robust_k})"]
        for h in self.history:
            tag = "it" if "test" not in h else h["test"]
            lines.append(f"  {tag} {h['iteration']}: level {_fmt(h['level'])}, failures "
                         f"{h['failures']}/{h['samples']}, acceptance {h['acceptance_rate']:.3f}, "
                         f"{h['seconds']:.1f} s")
        if self.dt_check:
            d = self.dt_check
            lines.append(f"  dt check: {d['changed']}/{d['states']} flags changed at dt/2 "
                         f"(tolerance {d['tolerance']:g}): {'passed' if d['passed'] else 'FAILED'}")
        if self.band:
            b = self.band
            lines.append(f"  band (width {b['width']:.4g}): {b['failures_at_delta']} failures in "
                         f"{b['samples']} samples at delta_hat, failure bound "
                         f"{b['bound_at_delta']:.3g} at confidence 1 - {b['beta']:g}; filter level "
                         f"{_fmt(b['filter_delta'])} ({b['status']})")
        lines.append(self.guarantee)
        return "\n".join(lines)


# ---------------------------------------------------------------- certificate files
def result_to_dict(result, private_key: Any = None) -> dict:
    """The sealed, JSON-ready certificate dict of a :class:`VerificationResult` (signed with
    ``private_key`` when given)."""
    d = {"schema": SCHEMA, "schema_version": SCHEMA_VERSION,
         "system": result.system_spec, "value_function": result.value_fingerprint,
         "certified": result.certified, "guarantee": result.guarantee}
    for f in FIELDS:
        d[f] = getattr(result, f)
    adversary = result.adversary
    if adversary is not None:  # derived from the rollout record; sealed with the rest
        d["adversary"] = adversary
    return seal(d, private_key)


def write_certificate(result, path: str | os.PathLike | None = None, private_key: Any = None
                      ) -> str:
    """Serialise ``result`` (sealed; signed with ``private_key``); write atomically to ``path`` if
    given. Returns the JSON text."""
    return write_json_atomic(path, result_to_dict(result, private_key))


def load_certificate(path: str | os.PathLike, vf=None, public_key: Any = None,
                     trust: Any = "default"):
    """Read a certificate; with ``vf``, check that it is bound to ``vf`` and its system; with
    ``public_key`` (PEM path, PEM text, key object, or ``"project"`` for the shipped key), that it
    is signed by that key; without, the trust policy ``trust`` (:mod:`safety_filter.trust.policy`:
    ``"default"`` refuses a certificate that claims to be a shipped model without a trusted
    signature and warns once about other unsigned ones, ``"strict"`` requires a trusted
    signature, ``"none"`` looks at no signature).

    Returns a :class:`~safety_filter.verification.verify.VerificationResult`. Raises ``ValueError`` for a file
    that is not a certificate, has another schema version, misses fields, was edited after it was
    issued (naming the field), or (with ``vf``) a fingerprint or system mismatch, or (with
    ``public_key``) a missing or invalid signature, or one the trust policy refuses.
    """
    from safety_filter.trust.registry import check_trust  # noqa: PLC0415

    record = read_certificate(path, vf, public_key)
    if public_key is None:
        check_trust(record, str(path), trust, path)
    return record_to_result(record, str(path))


def record_to_result(raw: Mapping, where: str = "certificate"):
    """A :class:`~safety_filter.verification.verify.VerificationResult` from a checked certificate dict."""
    d = decode(dict(raw))
    kwargs = {f: d.get(f, OPTIONAL_FIELDS.get(f)) for f in FIELDS}
    kwargs["system_spec"] = d["system"]
    kwargs["value_fingerprint"] = raw["value_function"]
    result = VerificationResult(**kwargs)
    if bool(raw.get("certified")) != result.certified:
        raise ValueError(f"{where}: 'certified' flag disagrees with status/converged")
    return result
