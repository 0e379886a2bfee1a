"""The reporting layer: an experiment's CSVs, plots, Markdown tables and summary.json.

``write_reports(out, config, summary, results)`` writes, from the configuration
(:class:`cartan.harness.experiment.ExperimentConfig`), the run-independent facts in ``summary``
(command, dataset, timing) and the per-run results:

* ``runs.csv``: test observation error vs parameter updates for every run (all sweeps);
* ``learning_curves.png``: one panel per depth, mean +- std over seeds, log-scale y (Figs 4-5);
* ``results.md``: final errors (mean +- std over seeds), ratios to the baseline, parameter
  counts, the equivariance error of every arm under every group, the data-efficiency table,
  the dataset and the timings;
* ``data_efficiency.csv`` / ``.png`` / ``.md``: final error vs training-set fraction;
* ``summary.json``: the command, the whole configuration, the dataset, the timings and every
  run's result (its spec, sizes, errors, equivariance and the file of its saved weights).

Numbers are written with ``repr`` (exact round trip) in the CSVs and JSON.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

__all__ = ["write_reports"]


def _frame_label(ref) -> str:
    """``generated.parking_torch``, ``/path/to/parking_torch.py`` -> ``parking_torch``;
    ``specs/half_cheetah.yaml`` -> ``half_cheetah``."""
    ref = str(ref)
    return Path(ref).stem if ref.endswith((".py", ".yaml", ".yml")) else ref.rsplit(".", 1)[-1]


def _mean_std(values) -> tuple[float, float]:
    a = np.asarray(values, dtype=float)
    return float(a.mean()), float(a.std(ddof=1)) if len(a) > 1 else 0.0


def _fmt(v: float) -> str:
    """Errors and spreads in one format: 3 significant digits, scientific."""
    return "0" if v == 0 else f"{v:.3e}"


def _group(results, fraction=1.0):
    """{(arm, depth): [results]} for runs at ``fraction``."""
    out: dict[tuple[str, int], list[dict]] = {}
    for r in results:
        s = r["spec"]
        if abs(s["fraction"] - fraction) < 1e-12:
            out.setdefault((s["arm"], s["depth"]), []).append(r)
    return out


def write_reports(out: Path, cfg, summary: dict, results: list[dict]) -> list[str]:
    """Write runs.csv, learning_curves.png, data_efficiency.{csv,md,png}, results.md and
    summary.json into ``out``; returns the names written."""
    # runs.csv: every evaluation point of every run
    with open(out / "runs.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["env", "arm", "depth", "width", "seed", "fraction", "n_train", "parameters",
                    "update", "test_error", "train_loss", "wall_s"])
        for r in results:
            s, h = r["spec"], r["history"]
            for k in range(len(h["updates"])):
                w.writerow([cfg.env, s["arm"], s["depth"], s["width"], s["seed"],
                            s["fraction"], r["n_train"], r["parameters"], h["updates"][k],
                            repr(h["test_error"][k]), repr(h["train_loss"][k]),
                            f"{h['wall_s'][k]:.3f}"])

    main = _group(results, 1.0)
    _plot_curves(out / "learning_curves.png", cfg, main)

    # data efficiency
    eff_rows = []
    eff_depths = cfg.efficiency_depths
    for f in sorted(cfg.fractions):
        grp = _group(results, f)
        for (arm, d), rs in sorted(grp.items()):
            if d not in eff_depths:
                continue
            for r in rs:
                eff_rows.append({"arm": arm, "depth": d, "fraction": f, "n_train": r["n_train"],
                                 "seed": r["spec"]["seed"], "final_error": r["final"],
                                 "best_error": r["best"]})
    with open(out / "data_efficiency.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["arm", "depth", "fraction", "n_train", "seed",
                                           "final_error", "best_error"])
        w.writeheader()
        for row in eff_rows:
            w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in row.items()})
    eff_md = _efficiency_table(cfg, eff_rows)
    (out / "data_efficiency.md").write_text(
        f"# {cfg.env}: data efficiency\n\n" + eff_md + "\n")
    if eff_rows:
        _plot_efficiency(out / "data_efficiency.png", cfg, eff_rows)

    (out / "results.md").write_text(_results_md(cfg, summary, main, eff_md))
    (out / "summary.json").write_text(json.dumps(_summary_json(summary, results), indent=2) + "\n")
    names = ["runs.csv", "learning_curves.png", "data_efficiency.csv", "data_efficiency.md"]
    return names + (["data_efficiency.png"] if eff_rows else []) + ["results.md", "summary.json"]


def _thousands(value, _pos=None) -> str:
    """Tick label: 12000 -> 12k."""
    return f"{value / 1000:g}k" if abs(value) >= 1000 else f"{value:g}"


def _plot_curves(path: Path, cfg, main: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    depths, arms = cfg.depths, cfg.arms
    fig, axes = plt.subplots(1, len(depths), figsize=(4.6 * len(depths), 3.6), squeeze=False)
    for ax, d in zip(axes[0], depths):
        for k, arm in enumerate(arms):
            rs = main.get((arm, d), [])
            if not rs:
                continue
            steps = np.asarray(rs[0]["history"]["updates"])
            errs = np.asarray([r["history"]["test_error"] for r in rs])
            mean, std = errs.mean(axis=0), errs.std(axis=0, ddof=1) if len(rs) > 1 else 0 * errs[0]
            ax.plot(steps, mean, color=f"C{k}", label=f"{arm}")
            lo = np.maximum(mean - std, mean * 1e-3)
            ax.fill_between(steps, lo, mean + std, color=f"C{k}", alpha=0.25, linewidth=0)
        ax.set_yscale("log")
        ax.xaxis.set_major_formatter(_thousands)
        ax.set_title(f"{cfg.env}: {d} hidden layer{'s' if d > 1 else ''} x {cfg.width}")
        ax.set_xlabel("parameter updates")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("test observation error")
    axes[0][0].legend()
    fig.suptitle(f"mean $\\pm$ std over {cfg.seeds} seeds", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _plot_efficiency(path: Path, cfg, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.2, 3.8))
    styles = ["-", "--", ":"]
    for k, arm in enumerate(cfg.arms):
        for j, d in enumerate(cfg.efficiency_depths):
            sel = [r for r in rows if r["arm"] == arm and r["depth"] == d]
            fr = sorted({r["fraction"] for r in sel})
            if not fr:
                continue
            stats = [_mean_std([r["final_error"] for r in sel if r["fraction"] == f]) for f in fr]
            n = [np.mean([r["n_train"] for r in sel if r["fraction"] == f]) for f in fr]
            mean = np.array([s[0] for s in stats])
            std = np.array([s[1] for s in stats])
            ax.errorbar(n, mean, yerr=std, color=f"C{k}", linestyle=styles[j % 3], marker="o",
                        capsize=3, label=f"{arm} (depth {d})")
    ax.set_xscale("log")
    ax.set_yscale("log")
    from matplotlib.ticker import NullFormatter

    ticks = sorted({(r["fraction"], int(round(np.mean([q["n_train"] for q in rows
                                                       if q["fraction"] == r["fraction"]]))))
                    for r in rows})
    ax.set_xticks([n for _, n in ticks])
    ax.set_xticklabels([f"{n}\n({f:.0%})" for f, n in ticks])
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("training transitions (fraction of the training split)")
    ax.set_ylabel(f"final test observation error ({cfg.train.updates} updates)")
    ax.set_title(f"{cfg.env}: data efficiency")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _efficiency_table(cfg, rows: list[dict]) -> str:
    if not rows:
        return "(no data-efficiency sweep)\n"
    arms = cfg.arms
    head = "| depth | fraction | train transitions | " + " | ".join(arms)
    ratios = [a for a in arms if a != "baseline"] if "baseline" in arms else []
    head += "".join(f" | {a} / baseline" for a in ratios) + " |\n"
    head += "|" + "---|" * (3 + len(arms) + len(ratios)) + "\n"
    lines = []
    for d in cfg.efficiency_depths:
        for f in sorted({r["fraction"] for r in rows}):
            sel = [r for r in rows if r["depth"] == d and r["fraction"] == f]
            if not sel:
                continue
            stats = {a: _mean_std([r["final_error"] for r in sel if r["arm"] == a]) for a in arms
                     if any(r["arm"] == a for r in sel)}
            n = int(np.mean([r["n_train"] for r in sel]))
            cells = [f"{_fmt(stats[a][0])} ± {_fmt(stats[a][1])}" if a in stats else "-"
                     for a in arms]
            rcells = [f"{stats[a][0] / stats['baseline'][0]:.3f}"
                      if a in stats and "baseline" in stats else "-" for a in ratios]
            lines.append(f"| {d} | {f:.0%} | {n} | " + " | ".join(cells + rcells) + " |")
    note = (f"\nFinal test observation error after {cfg.train.updates} updates, mean ± std "
            f"over {cfg.seeds} seeds; each seed trains on its own random subset of whole "
            f"training episodes (the same subset for every arm); the test set is always the "
            f"full held-out split.\n")
    return head + "\n".join(lines) + "\n" + note


def _results_md(cfg, summary: dict, main: dict, eff_md: str) -> str:
    env, arms, depths = cfg.env, cfg.arms, cfg.depths
    ratios = [a for a in arms if a != "baseline"] if "baseline" in arms else []
    ds, tm = summary["dataset"], summary["timing"]
    L = [f"# {env}: baseline vs symmetric dynamics models" + (" (quick)" if cfg.quick else ""),
         "",
         f"Test observation error (mean over test transitions of the sum over state dimensions "
         f"of the squared next-state error) after {cfg.train.updates} parameter updates, mean ± "
         f"std over {cfg.seeds} seeds. Width {cfg.width}, Adam lr "
         f"{cfg.train.lr:g}, weight decay {cfg.train.weight_decay:g}, batch "
         f"{cfg.train.batch_size}, {cfg.activation} activations, normalization fitted "
         f"on the training set (reduced coordinates for the symmetric arms).",
         "",
         "## Final test error", "",
         "| hidden layers | " + " | ".join(arms) + "".join(f" | {a} / baseline" for a in ratios)
         + " | parameters (" + ", ".join(arms) + ") |",
         "|" + "---|" * (2 + len(arms) + len(ratios))]
    for d in depths:
        stats = {a: _mean_std([r["final"] for r in main.get((a, d), [])]) for a in arms
                 if main.get((a, d))}
        cells = [f"{_fmt(stats[a][0])} ± {_fmt(stats[a][1])}" if a in stats else "-" for a in arms]
        rcells = [f"{stats[a][0] / stats['baseline'][0]:.3f}" if a in stats and "baseline" in stats
                  else "-" for a in ratios]
        params = [str(main[(a, d)][0]["parameters"]) if main.get((a, d)) else "-" for a in arms]
        L.append(f"| {d} | " + " | ".join(cells + rcells) + f" | {', '.join(params)} |")
    L += ["", "Best (minimum over evaluations) test error, mean over seeds: " + "; ".join(
        f"depth {d}: " + ", ".join(
            f"{a} {_fmt(float(np.mean([r['best'] for r in main[(a, d)]])))}"
            for a in arms if main.get((a, d))) for d in depths) + "."]

    # equivariance
    groups = list(cfg.frames)
    L += ["", "## Equivariance error", "",
          "max over state dims of |F(phi_g x, psi_g u) - phi_g F(x, u)|, F the trained model's "
          f"next-state prediction evaluated in float64, on {cfg.equiv_states} test states x "
          f"{cfg.equiv_groups} random group elements each (angles U(-pi, pi), translations N(0, 1)); "
          "mean and max over those and over all depths and seeds. Each column is one group "
          "(the generated module that defines it).", "",
          "| arm | " + " | ".join(f"{g} group ({_frame_label(cfg.frames[g])}): mean, max"
                                  for g in groups) + " |",
          "|" + "---|" * (1 + len(groups))]
    for a in arms:
        cells = []
        for g in groups:
            vals = [r["equivariance"][g] for d in depths for r in main.get((a, d), [])
                    if g in r["equivariance"]]
            if vals:
                cells.append(f"{_fmt(float(np.mean([v['mean'] for v in vals])))}, "
                             f"{_fmt(float(np.max([v['max'] for v in vals])))}")
            else:
                cells.append("-")
        L.append(f"| {a} | " + " | ".join(cells) + " |")

    L += ["", "## Data efficiency", "", eff_md.rstrip(), "",
          "## Setup", "",
          f"- command: `{summary['command']}`",
          f"- dataset: `{ds['path']}`, {ds['transitions']} transitions in {ds['episodes']} "
          f"episodes (policy `{ds['policy']}`, seed {ds['seed']}), split by episode "
          f"({cfg.test_fraction:.0%} test, split seed {cfg.split_seed}): {ds['train']} train, "
          f"{ds['test']} test" + (" (reused)" if ds["reused"] else ""),
          f"- evaluation every {cfg.train.eval_every} updates on the whole test split",
          "- frames: " + ", ".join(f"{a} = `{_frame_label(f)}`" for a, f in cfg.frames.items()),
          f"- timing: collection {tm['collect_s']:.0f} s, training {tm['train_wall_s']:.0f} s "
          f"wall with {tm['workers']} worker(s) on {tm['cpu_count']} CPU(s), total "
          f"{tm['total_s']:.0f} s",
          "", "Files: `runs.csv` (every evaluation of every run), `learning_curves.png`, "
          "`data_efficiency.csv`/`.png`/`.md`, `summary.json`.", ""]
    return "\n".join(L)


def _summary_json(summary: dict, results: list[dict]) -> dict:
    s = dict(summary)
    s["runs"] = [{k: r[k] for k in ("label", "spec", "n_train", "parameters", "final", "best",
                                    "train_s", "equivariance", "model")} for r in results]
    return s
