"""The env catalog: every registered env id, with the shipped verified model of its system.

    python -m hjr.catalog          # one row per env id: system, mode, shipped model, certified set
    python -m hjr.catalog --full   # the documentation's environments page (Markdown)

The env side (spaces, reward, cost, episode end, info keys) is read from the registry and the
env itself (:mod:`hj_envs.envs.catalog`). A shipped model belongs to an env id when its
certificate's system spec is the env's system spec exactly (same name, mode and parameters); the
certificate is loaded with :func:`safety_filter.trust.shipped.load_verified`, so its integrity,
signature and binding to the shipped weights are checked. The certified fraction is the one the
certificate records: the share of ``domain_samples`` uniform states of the domain that lie in
the recovered set ``{V(x, T) > delta}`` (reach: ``<``), from the validation run it was issued
with (``extra.validation``). Nothing is computed here that the certificate does not record.
The documentation builds its environments page with :func:`render_page` (``docs/hooks``).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

from hj_envs.envs.catalog import EnvDescription, describe_env, env_ids

__all__ = ["ShippedModel", "render_page", "render_table", "shipped_model_for", "shipped_models"]


@dataclass
class ShippedModel:
    """A shipped verified model, as its certificate records it."""

    name: str
    system_spec: dict
    delta: float
    epsilon: float
    beta: float
    method: str
    robust_k: int
    n_samples: int
    filter_delta: float | None  #: the shipped band file's level (None: no band file)
    certified_fraction: float | None  #: ``extra.validation.recovered_fraction``
    learned_fraction: float | None  #: ``extra.validation.learned_fraction``
    domain_samples: int | None
    validation_samples: int | None
    validation_failures: int | None


def shipped_models() -> list[ShippedModel]:
    """Every shipped verified model (:func:`safety_filter.trust.shipped.verified_names`)."""
    from safety_filter.trust.shipped import load_verified, verified_names
    from safety_filter.verification.band import shipped_band_for

    out = []
    for name in verified_names():
        vf, cert = load_verified(name)
        val = (cert.get("extra") or {}).get("validation") or {}
        band = shipped_band_for(cert)
        filter_delta = None
        if band is not None:
            filter_delta = float(band["band"].get("filter_delta", band["band"]["delta"]))
        out.append(ShippedModel(
            name=name, system_spec=vf.system.spec(), delta=float(cert["delta"]),
            epsilon=float(cert["epsilon"]), beta=float(cert["beta"]),
            method=str(cert.get("method") or "paper"), robust_k=int(cert.get("robust_k") or 0),
            n_samples=int(cert["n_samples"]), filter_delta=filter_delta,
            certified_fraction=val.get("recovered_fraction"),
            learned_fraction=val.get("learned_fraction"),
            domain_samples=val.get("domain_samples"), validation_samples=val.get("samples"),
            validation_failures=val.get("failures")))
    return out


def shipped_model_for(spec: dict, models: list[ShippedModel]) -> ShippedModel | None:
    """The model of ``models`` whose system spec is ``spec`` (compared canonically), or None."""
    from hj_envs.system import canonical

    for m in models:
        if canonical(m.system_spec) == canonical(spec):
            return m
    return None


def _frac(v: float | None) -> str:
    return "not recorded" if v is None else f"{v:.4f}"


def _code_list(keys: list[str]) -> str:
    return ", ".join(f"`{k}`" for k in keys)


def _entries(ids: list[str] | None) -> list[tuple[EnvDescription, ShippedModel | None]]:
    models = shipped_models()
    return [(d, shipped_model_for(d.system_spec, models))
            for d in (describe_env(i) for i in (env_ids() if ids is None else ids))]


def render_table(ids: list[str] | None = None) -> str:
    """One Markdown row per env id: system, mode, shipped model, certified / learned fraction."""
    lines = ["| env id | system | mode | shipped model | certified / learned fraction of the domain |",
             "|---|---|---|---|---|"]
    for d, m in _entries(ids):
        model = f"`{m.name}`" if m else "none"
        frac = (f"{_frac(m.certified_fraction)} / {_frac(m.learned_fraction)}" if m else "-")
        lines.append(f"| `{d.env_id}` | `{d.registry_name or d.system_name}` | {d.mode} | {model} "
                     f"| {frac} |")
    return "\n".join(lines) + "\n"


def _certificate_text(m: ShippedModel | None) -> str:
    if m is None:
        return "none: no shipped certificate is issued for this exact system"
    how = f"{m.method} method" + (f", robust k = {m.robust_k}" if m.robust_k else "")
    text = (f"`{m.name}`: delta-hat {m.delta:.6g} at epsilon {m.epsilon:g}, beta {m.beta:g} "
            f"({how}, N = {m.n_samples:,})")
    if m.filter_delta is not None:
        text += f"; the filter switches at the band file's level {m.filter_delta:.6g}"
    return text


def _volume_text(m: ShippedModel | None) -> str:
    if m is None:
        return "-"
    if m.certified_fraction is None:
        return "not recorded in the certificate"
    text = (f"{_frac(m.certified_fraction)} certified, {_frac(m.learned_fraction)} learned "
            f"(of {m.domain_samples:,} uniform states)")
    if m.validation_samples:
        text += (f"; {m.validation_failures:,} failures in {m.validation_samples:,} fresh states "
                 "of the certified set")
    return text


def render_page(ids: list[str] | None = None) -> str:
    """The environments page body: the summary table, then one table per env id."""
    entries = _entries(ids)
    lines = ["| env id | system | mode | observation | action | dt (s) | steps | shipped model "
             "| certified fraction |", "|---|---|---|---|---|---|---|---|---|"]
    for d, m in entries:
        lines.append(
            f"| [`{d.env_id}`](#{_anchor(d.env_id)}) | `{d.registry_name or d.system_name}` "
            f"| {d.mode} "
            f"| `{_shape(d.observation)}` | `{_shape(d.action)}` | {d.dt:g} | {d.max_episode_steps} "
            f"| {f'`{m.name}`' if m else 'none'} "
            f"| {_frac(m.certified_fraction) if m else '-'} |")
    for d, m in entries:
        params = ", ".join(f"`{k}` = {_short(v)}" for k, v in d.task_params.items()) or "-"
        rows = [("system", f"`{d.system}`"), ("task", f"`{d.task}`: {d.summary}"),
                ("task parameters", params), ("observation", d.observation),
                ("action", d.action)]
        if d.disturbance:
            rows.append(("disturbance", d.disturbance))
        rows += [("step", f"dt = {d.dt:g} s" + (f", deadline {d.deadline_s:g} s"
                                                  if d.deadline_s is not None else "")),
                 ("start", d.start), ("reward", d.reward), ("cost (`info[\"cost\"]`)", d.cost),
                 ("episode end", d.termination),
                 ("info keys, `reset`", _code_list(d.reset_info)),
                 ("info keys, `step`", _code_list(d.step_info)),
                 ("shipped model", _certificate_text(m)), ("certified set", _volume_text(m))]
        lines += ["", f"## `{d.env_id}` {{#{_anchor(d.env_id)}}}", "", "| | |", "|---|---|"]
        lines += [f"| {k} | {v.replace('|', '&#124;')} |" for k, v in rows]
    return "\n".join(lines) + "\n"


def _anchor(env_id: str) -> str:
    return env_id.replace("/", "-").lower()


def _shape(text: str) -> str:
    """The ``Box(...)`` at the start of a description."""
    return text.split("`")[1] if "`" in text else text


def _short(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, (list, tuple)):
        return "(" + ", ".join(_short(x) for x in v) + ")"
    return f"{v}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m hjr.catalog", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--full", action="store_true", help="the full environments page (Markdown)")
    args = p.parse_args(argv)
    print(render_page() if args.full else render_table(), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
