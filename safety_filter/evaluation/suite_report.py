"""The RL suite's outputs from its records (:mod:`safety_filter.evaluation.suite`): a markdown
table (mean +- std over seeds per env, algorithm and arm), learning-curve PNGs per env, and a
section of a documentation page rewritten between two markers.

Table columns (training arms: the training run's metrics, then the final policy's evaluation as
the arm deploys it; the ``deployed`` arm: evaluation only, failures "bare -> behind the filter";
``std`` is the sample standard deviation over seeds, shown only with two or more):

* *train failures*: failed training episodes (:class:`~safety_filter.evaluation.metrics.StepMetrics`),
  then per 1,000 steps; *from certified starts*: the filtered arms' failed training episodes that
  started inside the certified set, and (in brackets) those from the other starts;
* *return*: the mean return of the last 100 training episodes, and of the evaluation episodes;
* *eval failures*: failed evaluation episodes, with (in square brackets, where the records have
  it) those that started inside the certified set;
* *interventions*, *deviation* (mean ``||applied - agent||``), *chattering* (mean
  ``||applied_t - applied_{t-1}||``), *longest cost run*: training metrics (``deployed``: evaluation);
* *latency*: the filter core's median seconds per vector step at 1 and at the most rows timed,
  in milliseconds; *wall*: the run's total seconds.
"""

from __future__ import annotations

import math
import re
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from safety_filter.evaluation.suite import ARMS

__all__ = ["SECTION_BEGIN", "SECTION_END", "budgets_text", "plot_band", "plot_curves", "publish",
           "render_table", "write_section"]

SECTION_BEGIN = "<!-- rl-suite:begin -->"
SECTION_END = "<!-- rl-suite:end -->"
#: the arms that train (one learning curve each)
TRAINING_ARMS = ("unfiltered", "penalty", "switch", "smooth")


def _stat(values: Sequence[float | None], fmt: str = ".3g") -> str:
    vals = [float(v) for v in values if v is not None and not math.isnan(float(v))]
    if not vals:
        return "-"
    if len(vals) == 1:
        return format(vals[0], fmt)
    return f"{np.mean(vals):{fmt}} ± {np.std(vals, ddof=1):.2g}"


def _seeds(n: int) -> str:
    return f"{n} seed" if n == 1 else f"{n} seeds"


def _groups(records: list[dict]) -> dict[tuple[str, str, str], list[dict]]:
    out: dict[tuple[str, str, str], list[dict]] = {}
    for r in records:
        c = r["cell"]
        out.setdefault((c["env_id"], c["algo"], c["arm"]), []).append(r)
    order = {a: i for i, a in enumerate(ARMS)}
    return dict(sorted(out.items(), key=lambda kv: (kv[0][0], kv[0][1], order[kv[0][2]])))


def _latency(rows: list[dict]) -> str:
    if not all("latency" in r for r in rows):
        return "-"
    keys = sorted(rows[0]["latency"], key=int)
    parts = [_stat([1e3 * r["latency"][k]["median_s"] for r in rows], ".3g") for k in
             (keys[0], keys[-1])]
    return f"{parts[0]} / {parts[1]} ({keys[0]} / {keys[-1]} rows)"


def _train_cells(rows: list[dict]) -> list[str]:
    tr = [r["training"] for r in rows]
    cert = "-"
    if all("failed_from_certified_starts" in t for t in tr):
        cert = (f"{_stat([t['failed_from_certified_starts'] for t in tr])} "
                f"({_stat([t['failed_from_other_starts'] for t in tr])})")
    return [_stat([t["timesteps_run"] for t in tr], ".0f"),
            _stat([t["failures"] for t in tr]), _stat([t["failures_per_1000_steps"] for t in tr]),
            cert, _stat([t["return_last100"] for t in tr])]


def _eval_failures(evals: list[dict]) -> str:
    """The evaluation episodes that failed, mean +- std over seeds, with the share that started
    inside the certified set in brackets where the records carry it (the filter's promise is
    about those)."""
    out = _stat([e["failures"] for e in evals])
    if all("failures_from_certified_starts" in e for e in evals):
        out += f" [certified {_stat([e['failures_from_certified_starts'] for e in evals])}]"
    return out


def render_table(records: list[dict]) -> str:
    """The markdown table of ``records`` (module docstring for the columns)."""
    head = ("| env | algo | arm | seeds | steps | train failures | per 1k steps | from certified "
            "(other) starts | train return (last 100) | eval return | eval failures | "
            "interventions | deviation | chattering | longest cost run | filter latency ms | "
            "wall s |")
    lines = [head, "|" + "---|" * 17]
    for (env, algo, arm), rows in _groups(records).items():
        label = f"| `{env.split('/')[-1]}` | {algo.upper()} | {arm} | {len(rows)} "
        if any(r["status"] == "skipped" for r in rows):
            lines.append(label + f"| skipped: {rows[0]['reason']} " + "| " * 12 + "|")
            continue
        ev = [r["eval"] for r in rows]
        n = ev[0]["episodes"]
        if arm == "deployed":
            before = [r["eval_before"] for r in rows]
            train = ["-"] * 5
            fails = f"{_eval_failures(before)} → {_eval_failures(ev)}"
            src = ev
        else:
            train = _train_cells(rows)
            fails = _eval_failures(ev)
            src = [r["training"] for r in rows]
        cells = [*train, _stat([e["mean_return"] for e in ev]), f"{fails} (of {n})",
                 _stat([s["intervention_rate"] for s in src]),
                 _stat([s["mean_deviation"] for s in src]), _stat([s["chattering"] for s in src]),
                 _stat([s["longest_cost_run"] for s in src]), _latency(rows),
                 _stat([r["wall_s"]["total"] for r in rows], ".0f")]
        lines.append(label + "| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_band(ax, t: Sequence[float], curves: Sequence[Sequence[float]], color: str,
              label: str) -> None:
    """On ``ax``: the mean of ``curves`` (one per seed, NaN where undefined) against ``t``, shaded
    from their minimum to their maximum."""
    y = np.array(curves, dtype=float)
    with warnings.catch_warnings():  # all-NaN columns before the first episode
        warnings.simplefilter("ignore", RuntimeWarning)
        mean, lo, hi = np.nanmean(y, 0), np.nanmin(y, 0), np.nanmax(y, 0)
    ax.plot(np.asarray(t), mean, color=color, label=label)
    ax.fill_between(np.asarray(t), lo, hi, color=color, alpha=0.2, linewidth=0)


def plot_curves(records: list[dict], figdir: str | Path, prefix: str = "rl_suite") -> list[str]:
    """One PNG per env, ``<figdir>/<prefix>_<env>.png``: for each algorithm, the mean return of
    the last 100 training episodes and the cumulative failed training episodes against timesteps,
    one line per training arm (mean over seeds, shaded from the minimum to the maximum seed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figdir = Path(figdir)
    figdir.mkdir(parents=True, exist_ok=True)
    ok = [r for r in records if r["status"] == "ok" and "curve" in r]
    written = []
    for env in dict.fromkeys(r["cell"]["env_id"] for r in ok):
        algos = list(dict.fromkeys(r["cell"]["algo"] for r in ok if r["cell"]["env_id"] == env))
        fig, axes = plt.subplots(len(algos), 2, figsize=(11, 3.6 * len(algos)), squeeze=False)
        for row, algo in zip(axes, algos):
            for arm, color in zip(TRAINING_ARMS, ("tab:red", "tab:orange", "tab:blue",
                                                  "tab:green")):
                sel = [r for r in ok if (r["cell"]["env_id"], r["cell"]["algo"],
                                         r["cell"]["arm"]) == (env, algo, arm)]
                if not sel:
                    continue
                for ax, key in zip(row, ("return_last100", "failures")):
                    plot_band(ax, sel[0]["curve"]["timesteps"], [r["curve"][key] for r in sel],
                              color, f"{arm} ({_seeds(len(sel))})")
            name = env.split("/")[-1]
            row[0].set(xlabel="timesteps", ylabel="return (last 100 episodes)",
                       title=f"{name}, {algo.upper()}: training return")
            row[1].set(xlabel="timesteps", ylabel="failed episodes (cumulative)",
                       title=f"{name}, {algo.upper()}: failures while training")
            for ax in row:
                ax.grid(alpha=0.3)
                ax.legend(fontsize=8)
        fig.text(0.5, 0.005, "mean over seeds; shading: min to max", ha="center", fontsize=8)
        fig.tight_layout(rect=(0, 0.02, 1, 1))
        slug = re.sub(r"[^A-Za-z0-9]+", "-", env.split("/")[-1]).strip("-").lower()
        path = figdir / f"{prefix}_{slug}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(str(path))
    return written


def write_section(page: str | Path, text: str) -> None:
    """Replace what lies between :data:`SECTION_BEGIN` and :data:`SECTION_END` in ``page`` with
    ``text`` (atomically); ``ValueError`` when the page lacks the markers."""
    from hj_envs.fileio import atomic_write_text

    page = Path(page)
    src = page.read_text()
    i, j = src.find(SECTION_BEGIN), src.find(SECTION_END)
    if i < 0 or j < i:
        raise ValueError(f"{page} has no {SECTION_BEGIN} ... {SECTION_END} section to rewrite")
    atomic_write_text(page, src[:i + len(SECTION_BEGIN)] + "\n" + text.strip("\n") + "\n"
                      + src[j:])


def budgets_text(cells: list[dict]) -> str:
    """The cells' timesteps per env and algorithm, one clause per env."""
    per: dict[str, dict[str, int]] = {}
    for c in cells:
        per.setdefault(c["env_id"].split("/")[-1], {})[c["algo"].upper()] = c["timesteps"]
    return "; ".join(f"`{env}` " + ", ".join(f"{a} {n:,}" for a, n in b.items())
                     for env, b in per.items())


def publish(records: list[dict], cells: list[dict], command: str, label: str,
            table_path: str | Path | None = None, figdir: str | Path | None = None,
            page: str | Path | None = None, log=print) -> str:
    """The suite's section: ``label``, the command, the budgets and settings, the table and the
    figures (PNGs written to ``figdir``, linked relative to ``page``); written to ``table_path``
    and into ``page`` between the markers when given. Returns the section's markdown."""
    import os

    from hj_envs.fileio import atomic_write_text

    c0 = cells[0]
    seeds = sorted({c["seed"] for c in cells})
    done = sum(r["status"] in ("ok", "skipped") for r in records)
    text = [f"**{label}**", "", f"`{command}`", "",
            f"{done} of {len(cells)} runs recorded; seeds {', '.join(map(str, seeds))}; "
            f"{c0['n_envs']} batched rows; {c0['eval_episodes']} evaluation episodes; "
            f"reward penalty lambda = {c0['penalty']:g}; filter margin "
            f"{'derived' if c0['margin'] is None else c0['margin']}; filter latency at "
            f"{' and '.join(map(str, c0['latency_rows']))} rows. Timesteps per run: "
            f"{budgets_text(cells)}.", "", render_table(records)]
    if figdir is not None:
        base = Path(page).parent if page is not None else Path(".")
        for path in plot_curves(records, figdir):
            rel = os.path.relpath(path, base).replace(os.sep, "/")
            text += [f"![{Path(path).stem}]({rel})", ""]
            log(f"wrote {path}")
    md = "\n".join(text)
    if table_path is not None:
        Path(table_path).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(table_path, md)
        log(f"wrote {table_path}")
    if page is not None:
        write_section(page, md)
        log(f"wrote the section of {page}")
    return md
