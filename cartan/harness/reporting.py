"""The reporting layer: an experiment's CSVs, plots, Markdown tables and summary.json.

``write_reports(out, config, summary, results)`` writes, from the configuration
(:class:`cartan.harness.config.ExperimentConfig`), the run-independent facts in ``summary``
(command, datasets, timing) and the per-run results:

* ``runs.csv``: the validation observation error (and training loss) at every evaluation of
  every run (all sweeps): the learning curves;
* ``convergence.csv``: per run, the update of the selected (best-on-validation) checkpoint,
  where the run stopped and why (``patience``: early stopping; ``cap``: the updates budget,
  i.e. *budget-bound*), its validation and test errors, Gaussian NLL, training time;
* ``rollout.csv``: per run, the open-loop rollout error on the test split at each horizon;
* ``per_component.csv``: per run, the test error of each state component;
* ``equivariance.csv``: per full-data run and group, the equivariance error with group
  elements within the data's range and wide;
* ``datasets.csv`` and ``sources.csv``: the datasets (source, seed, sizes, episode lengths)
  and the test errors of the data sweep (every dataset, at the sweep depths);
* ``data_efficiency.csv`` / ``.md`` / ``.png``: test error vs training-set fraction;
* ``learning_curves.png``: validation error vs updates, one panel per depth, mean +- std over
  seeds, log-scale y (like the paper's Figs 4-5); ``rollout.png``: rollout error vs horizon;
  ``sources.png``: test error per data source;
* ``results.md``: the tables above, with the budget-bound runs marked;
* ``summary.json``: the command, the whole configuration, the datasets, the timings, the
  platform (CPU model and capability, library versions, threads: cartan.harness.machine) and every
  run's result (its spec, sizes, errors, convergence, equivariance and the file of its
  selected checkpoint, ``models/<run>.pt``).

Numbers are written with ``repr`` (exact round trip) in the CSVs and JSON.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

__all__ = ["write_reports"]

RUN_KEYS = ["arm", "depth", "width", "seed", "fraction", "source", "data_seed"]


def _frame_label(ref) -> str:
    """``generated.parking_torch``, ``/path/to/parking_torch.py`` -> ``parking_torch``;
    ``specs/half_cheetah.yaml`` -> ``half_cheetah``."""
    ref = str(ref)
    return Path(ref).stem if ref.lower().endswith((".py", ".yaml", ".yml")) else ref.rsplit(".", 1)[-1]


def _mean_std(values) -> tuple[float, float]:
    a = np.asarray([v for v in values if v is not None], dtype=float)
    if not len(a):
        return float("nan"), float("nan")
    return float(a.mean()), float(a.std(ddof=1)) if len(a) > 1 else 0.0


def _fmt(v: float) -> str:
    """Errors and spreads in one format: 3 significant digits, scientific."""
    if v is None or not np.isfinite(v):
        return "-"
    return "0" if v == 0 else f"{v:.3e}"


def _pm(values) -> str:
    m, s = _mean_std(values)
    return "-" if not np.isfinite(m) else f"{_fmt(m)} ± {_fmt(s)}"


def _cell(v):
    return repr(v) if isinstance(v, float) else ("" if v is None else v)


def _write_csv(path: Path, header: list[str], rows) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for row in rows:
            w.writerow([_cell(v) for v in row])


def _key(r) -> list:
    s = r["spec"]
    return [s[k] for k in RUN_KEYS]


def _main(results, cfg):
    """{(arm, depth): [results]} of the main grid (main dataset, all the training split)."""
    out: dict[tuple[str, int], list[dict]] = {}
    for r in results:
        s = r["spec"]
        if s["main_data"] and s["fraction"] >= 1.0:
            out.setdefault((s["arm"], s["depth"]), []).append(r)
    return out


def _ratio(stats: dict, arm: str) -> str:
    if arm not in stats or "baseline" not in stats or not stats["baseline"]:
        return "-"
    return f"{stats[arm] / stats['baseline']:.3f}"


def write_reports(out: Path, cfg, summary: dict, results: list[dict]) -> list[str]:
    """Write the CSVs, plots, results.md and summary.json into ``out``; returns the names."""
    names = []

    def rows_runs():
        for r in results:
            h = r["history"]
            for k in range(len(h["updates"])):
                yield [cfg.env] + _key(r) + [r["n_train"], r["parameters"], h["updates"][k],
                                             h["val_error"][k], h["train_loss"][k],
                                             f"{h['wall_s'][k]:.3f}"]
    _write_csv(out / "runs.csv", ["env"] + RUN_KEYS + ["n_train", "parameters", "update",
                                                       "val_error", "train_loss", "wall_s"],
               rows_runs())
    _write_csv(out / "convergence.csv",
               ["env"] + RUN_KEYS + ["n_train", "best_update", "stopped_update", "stop_reason",
                                     "budget_bound", "best_val_error", "test_error", "nll",
                                     "train_s"],
               ([cfg.env] + _key(r) + [r["n_train"], r["best_update"], r["stopped_update"],
                                       r["stop_reason"], r["budget_bound"], r["best_val"],
                                       r["test_error"], r["nll"], f"{r['train_s']:.2f}"]
                for r in results))
    _write_csv(out / "rollout.csv", ["env"] + RUN_KEYS + ["horizon", "rollout_error"],
               ([cfg.env] + _key(r) + [int(h), e] for r in results
                for h, e in r["rollout"].items()))
    state_names = summary.get("state_names") or [f"x{i}" for i in
                                                 range(len(results[0]["per_component"]))]
    _write_csv(out / "per_component.csv", ["env"] + RUN_KEYS + ["component", "test_error"],
               ([cfg.env] + _key(r) + [state_names[i], e] for r in results
                for i, e in enumerate(r["per_component"])))
    _write_csv(out / "equivariance.csv",
               ["env"] + RUN_KEYS + ["group", "range", "mean", "max", "relative"],
               ([cfg.env] + _key(r) + [g, which, v[which]["mean"], v[which]["max"],
                                       v[which]["relative"]]
                for r in results for g, v in r["equivariance"].items()
                for which in ("in_range", "wide")))
    ds_keys = ["source", "seed", "transitions", "episodes", "median_episode_length", "train",
               "val", "test", "reused", "collect_s"]
    _write_csv(out / "datasets.csv", ds_keys, ([d[k] for k in ds_keys]
                                               for d in summary["datasets"]))
    sweep = [r for r in results if r["spec"]["fraction"] >= 1.0
             and r["spec"]["depth"] in cfg.sweep_depths and r["spec"]["arm"] in cfg.sweep_arms]
    _write_csv(out / "sources.csv", ["env"] + RUN_KEYS + ["test_error", "best_update",
                                                          "budget_bound"] +
               [f"rollout_{h}" for h in cfg.rollout_horizons],
               ([cfg.env] + _key(r) + [r["test_error"], r["best_update"], r["budget_bound"]]
                + [r["rollout"][str(h)] for h in cfg.rollout_horizons] for r in sweep))
    names += ["runs.csv", "convergence.csv", "rollout.csv", "per_component.csv",
              "equivariance.csv", "datasets.csv", "sources.csv"]

    main = _main(results, cfg)
    _plot_curves(out / "learning_curves.png", cfg, main)
    _plot_rollout(out / "rollout.png", cfg, main)
    names += ["learning_curves.png", "rollout.png"]
    if len(summary["datasets"]) > 1 and sweep:
        _plot_sources(out / "sources.png", cfg, sweep)
        names.append("sources.png")

    # data efficiency
    eff_rows = []
    for r in results:
        s = r["spec"]
        if s["main_data"] and s["depth"] in cfg.efficiency_depths and \
                s["arm"] in cfg.efficiency_arms and (s["fraction"] in cfg.fractions):
            eff_rows.append({"arm": s["arm"], "depth": s["depth"], "fraction": s["fraction"],
                             "n_train": r["n_train"], "seed": s["seed"],
                             "test_error": r["test_error"], "best_update": r["best_update"],
                             "stopped_update": r["stopped_update"],
                             "budget_bound": r["budget_bound"]})
    eff_rows.sort(key=lambda e: (e["depth"], e["fraction"], e["arm"], e["seed"]))
    eff_keys = ["arm", "depth", "fraction", "n_train", "seed", "test_error", "best_update",
                "stopped_update", "budget_bound"]
    _write_csv(out / "data_efficiency.csv", eff_keys, ([e[k] for k in eff_keys]
                                                       for e in eff_rows))
    eff_md = _efficiency_table(cfg, eff_rows)
    (out / "data_efficiency.md").write_text(f"# {cfg.env}: data efficiency\n\n" + eff_md + "\n")
    names += ["data_efficiency.csv", "data_efficiency.md"]
    if eff_rows and len({e["fraction"] for e in eff_rows}) > 1:
        _plot_efficiency(out / "data_efficiency.png", cfg, eff_rows)
        names.append("data_efficiency.png")

    (out / "results.md").write_text(_results_md(cfg, summary, results, main, sweep, eff_md,
                                                state_names))
    (out / "summary.json").write_text(json.dumps(_summary_json(summary, results), indent=2)
                                      + "\n")
    return names + ["results.md", "summary.json"]


# ---------------------------------------------------------------------------------------------
# plots
# ---------------------------------------------------------------------------------------------


def _thousands(value, _pos=None) -> str:
    """Tick label: 12000 -> 12k."""
    return f"{value / 1000:g}k" if abs(value) >= 1000 else f"{value:g}"


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _held_curves(rs: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """(updates, errors (runs, points)) on the union of the runs' evaluation points; a run that
    stopped early holds its selected checkpoint's validation error from then on."""
    steps = sorted({u for r in rs for u in r["history"]["updates"]})
    errs = np.empty((len(rs), len(steps)))
    for i, r in enumerate(rs):
        h = dict(zip(r["history"]["updates"], r["history"]["val_error"]))
        for j, s in enumerate(steps):
            errs[i, j] = h.get(s, r["best_val"]) if s <= r["stopped_update"] else r["best_val"]
    return np.asarray(steps), errs


def _plot_curves(path: Path, cfg, main: dict) -> None:
    plt = _pyplot()
    depths, arms = cfg.depths, cfg.arms
    fig, axes = plt.subplots(1, len(depths), figsize=(4.6 * len(depths), 3.8), squeeze=False)
    for ax, d in zip(axes[0], depths):
        for k, arm in enumerate(arms):
            rs = main.get((arm, d), [])
            if not rs:
                continue
            steps, errs = _held_curves(rs)
            mean = errs.mean(axis=0)
            std = errs.std(axis=0, ddof=1) if len(rs) > 1 else 0 * mean
            ax.plot(steps, mean, color=f"C{k}", label=arm)
            ax.fill_between(steps, np.maximum(mean - std, mean * 1e-3), mean + std,
                            color=f"C{k}", alpha=0.2, linewidth=0)
            for r in rs:  # where each run stopped
                ax.plot([r["stopped_update"]], [r["best_val"]], marker="|", color=f"C{k}",
                        markersize=8)
        ax.set_yscale("log")
        ax.xaxis.set_major_formatter(_thousands)
        ax.set_title(f"{cfg.env}: {d} hidden layer{'s' if d > 1 else ''} x {cfg.width}")
        ax.set_xlabel("parameter updates")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("validation observation error")
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"mean $\\pm$ std over {cfg.seeds} seeds; | marks where a run stopped (it "
                 "holds its selected checkpoint's error after)", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_rollout(path: Path, cfg, main: dict) -> None:
    plt = _pyplot()
    depths, arms = cfg.depths, cfg.arms
    horizons = [1] + list(cfg.rollout_horizons)
    fig, axes = plt.subplots(1, len(depths), figsize=(4.2 * len(depths), 3.6), squeeze=False)
    for ax, d in zip(axes[0], depths):
        for k, arm in enumerate(arms):
            rs = main.get((arm, d), [])
            if not rs:
                continue
            vals = [[r["test_error"]] + [r["rollout"][str(h)] for h in cfg.rollout_horizons]
                    for r in rs]
            stats = [_mean_std([v[j] for v in vals]) for j in range(len(horizons))]
            ax.errorbar(horizons, [s[0] for s in stats], yerr=[s[1] for s in stats],
                        color=f"C{k}", marker="o", capsize=3, label=arm)
        ax.set_yscale("log")
        ax.set_xticks(horizons)
        ax.set_title(f"{cfg.env}: {d} hidden layer{'s' if d > 1 else ''}")
        ax.set_xlabel("open-loop horizon (steps)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("test rollout error")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_sources(path: Path, cfg, sweep: list[dict]) -> None:
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(cfg.sweep_depths), figsize=(5.5 * len(cfg.sweep_depths), 3.8),
                             squeeze=False)
    for ax, d in zip(axes[0], cfg.sweep_depths):
        width = 0.8 / max(1, len(cfg.sweep_arms))
        for k, arm in enumerate(cfg.sweep_arms):
            stats = [_mean_std([r["test_error"] for r in sweep if r["spec"]["arm"] == arm
                                and r["spec"]["depth"] == d and r["spec"]["source"] == s])
                     for s in cfg.sources]
            xs = np.arange(len(cfg.sources)) + (k - (len(cfg.sweep_arms) - 1) / 2) * width
            ax.bar(xs, [s[0] for s in stats], width, yerr=[s[1] for s in stats],
                   color=f"C{cfg.arms.index(arm)}", capsize=3, label=arm)
        ax.set_xticks(np.arange(len(cfg.sources)))
        ax.set_xticklabels(cfg.sources)
        ax.set_yscale("log")
        ax.set_title(f"{cfg.env}: depth {d}, {len(cfg.data_seeds)} dataset seeds x "
                     f"{cfg.seeds} init seeds")
        ax.set_ylabel("test observation error")
        ax.grid(True, which="both", axis="y", alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_efficiency(path: Path, cfg, rows: list[dict]) -> None:
    plt = _pyplot()
    from matplotlib.ticker import NullFormatter

    fig, ax = plt.subplots(figsize=(5.4, 3.9))
    styles = ["-", "--", ":"]
    for k, arm in enumerate(cfg.efficiency_arms):
        for j, d in enumerate(cfg.efficiency_depths):
            sel = [r for r in rows if r["arm"] == arm and r["depth"] == d]
            fr = sorted({r["fraction"] for r in sel})
            if not fr:
                continue
            stats = [_mean_std([r["test_error"] for r in sel if r["fraction"] == f]) for f in fr]
            n = [np.mean([r["n_train"] for r in sel if r["fraction"] == f]) for f in fr]
            ax.errorbar(n, [s[0] for s in stats], yerr=[s[1] for s in stats],
                        color=f"C{cfg.arms.index(arm)}", linestyle=styles[j % 3], marker="o",
                        capsize=3, label=f"{arm} (depth {d})")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ticks = sorted({(r["fraction"], int(round(np.mean([q["n_train"] for q in rows
                                                       if q["fraction"] == r["fraction"]]))))
                    for r in rows})
    ax.set_xticks([n for _, n in ticks])
    ax.set_xticklabels([f"{n}\n({f:.0%})" for f, n in ticks])
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("training transitions (fraction of the training split)")
    ax.set_ylabel("test observation error (selected checkpoint)")
    ax.set_title(f"{cfg.env}: data efficiency")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------
# Markdown
# ---------------------------------------------------------------------------------------------


def _bound(rs: list[dict]) -> str:
    n = sum(bool(r["budget_bound"]) for r in rs)
    return f"{n}/{len(rs)}"


def _efficiency_table(cfg, rows: list[dict]) -> str:
    if not rows:
        return "(no data-efficiency sweep)\n"
    arms = [a for a in cfg.efficiency_arms if any(r["arm"] == a for r in rows)]
    ratios = [a for a in arms if a != "baseline"] if "baseline" in arms else []
    head = ("| depth | fraction | train transitions | " + " | ".join(arms)
            + "".join(f" | {a} / baseline" for a in ratios)
            + " | best update (" + ", ".join(arms) + ") | budget-bound |\n")
    head += "|" + "---|" * (5 + len(arms) + len(ratios)) + "\n"
    lines = []
    for d in cfg.efficiency_depths:
        for f in sorted({r["fraction"] for r in rows}):
            sel = [r for r in rows if r["depth"] == d and r["fraction"] == f]
            if not sel:
                continue
            by = {a: [r for r in sel if r["arm"] == a] for a in arms}
            stats = {a: _mean_std([r["test_error"] for r in by[a]])[0] for a in arms if by[a]}
            n = int(np.mean([r["n_train"] for r in sel]))
            best = ", ".join(f"{np.mean([r['best_update'] for r in by[a]]):.0f}" if by[a] else "-"
                             for a in arms)
            lines.append(f"| {d} | {f:.0%} | {n} | "
                         + " | ".join(_pm([r["test_error"] for r in by[a]]) for a in arms)
                         + "".join(f" | {_ratio(stats, a)}" for a in ratios)
                         + f" | {best} | {_bound(sel)} |")
    note = (f"\nTest observation error of the selected (best-on-validation) checkpoint, mean ± "
            f"std over {cfg.seeds} seeds; each seed trains on its own random subset of whole "
            f"training episodes (the same subset for every arm); validation and test are always "
            f"the full held-out splits. Early stopping on validation (patience "
            f"{cfg.train.patience} evaluations at {cfg.train.min_improvement:.0%}, cap "
            f"{cfg.train.updates} updates); budget-bound: runs that reached the cap still "
            f"improving.\n")
    return head + "\n".join(lines) + "\n" + note


def _results_md(cfg, summary: dict, results, main: dict, sweep, eff_md: str,
                state_names) -> str:
    env, arms, depths, tc = cfg.env, cfg.arms, cfg.depths, cfg.train
    ratios = [a for a in arms if a != "baseline"] if "baseline" in arms else []
    ds, tm = summary["dataset"], summary["timing"]
    n_bound = sum(bool(r["budget_bound"]) for r in results)
    L = [f"# {env}: dynamics models with and without symmetry" + (" (quick)" if cfg.quick else ""),
         "",
         f"Main dataset: source `{ds['source']}`, seed {ds['seed']}, {ds['transitions']} "
         f"transitions, split by episode into {ds['train']} train / {ds['val']} validation / "
         f"{ds['test']} test transitions. Width {cfg.width}, Adam lr {tc.lr:g}, weight decay "
         f"{tc.weight_decay:g}; deterministic arms: batch {tc.batch_size}, {cfg.activation}, "
         f"MSE; ensembles: {cfg.members} members, batch {cfg.ensemble_batch_size} per member, "
         f"{cfg.ensemble_activation}, Gaussian NLL. Validation every {tc.eval_every} updates; "
         f"the checkpoint kept is the best on validation; a run stops when the validation "
         f"error has not improved by more than {tc.min_improvement:.0%} on its best for "
         f"{tc.patience} evaluations, or at the cap of {tc.updates} updates "
         f"(**budget-bound**: {n_bound} of {len(results)} runs). Test metrics are measured "
         f"once, on the selected checkpoint. Mean ± std over {cfg.seeds} initialisation seeds.",
         "",
         "## Test observation error (the paper's metric)", "",
         "| hidden layers | " + " | ".join(arms) + "".join(f" | {a} / baseline" for a in ratios)
         + " |",
         "|" + "---|" * (1 + len(arms) + len(ratios))]
    for d in depths:
        stats = {a: _mean_std([r["test_error"] for r in main.get((a, d), [])])[0] for a in arms
                 if main.get((a, d))}
        L.append(f"| {d} | " + " | ".join(_pm([r["test_error"] for r in main.get((a, d), [])])
                                          for a in arms)
                 + "".join(f" | {_ratio(stats, a)}" for a in ratios) + " |")
    params = "; ".join(f"depth {d}: " + ", ".join(
        f"{a} {main[(a, d)][0]['parameters']}" for a in arms if main.get((a, d))) for d in depths)
    L += ["", f"Parameters: {params}.", ""]

    L += ["## Convergence", "",
          "Update of the selected checkpoint and where the run stopped (mean over seeds), and "
          "how many runs were budget-bound (reached the cap still improving): "
          "`convergence.csv`, curves in `learning_curves.png`.", "",
          "| arm | " + " | ".join(f"depth {d}: best / stopped / bound" for d in depths) + " |",
          "|" + "---|" * (1 + len(depths))]
    for a in arms:
        cells = []
        for d in depths:
            rs = main.get((a, d), [])
            cells.append("-" if not rs else
                         f"{np.mean([r['best_update'] for r in rs]):.0f} / "
                         f"{np.mean([r['stopped_update'] for r in rs]):.0f} / {_bound(rs)}")
        L.append(f"| {a} | " + " | ".join(cells) + " |")

    H = list(cfg.rollout_horizons)
    L += ["", "## Open-loop rollout error", "",
          "From every step of a test episode with at least H recorded steps ahead, the model "
          "is rolled out H steps on the recorded controls; mean over starts of the sum over "
          "state dimensions of the squared error at step H (`rollout.csv`, `rollout.png`).", "",
          "| hidden layers | arm | " + " | ".join(f"H = {h}" for h in H) + " |",
          "|" + "---|" * (2 + len(H))]
    for d in depths:
        for a in arms:
            rs = main.get((a, d), [])
            if rs:
                L.append(f"| {d} | {a} | " + " | ".join(_pm([r["rollout"][str(h)] for r in rs])
                                                       for h in H) + " |")
    ens = [a for a in arms if any(r["nll"] is not None for d in depths
                                  for r in main.get((a, d), []))]
    if ens:
        L += ["", "Gaussian NLL per test transition (nats, state coordinates, the ensemble's "
              "mixture moments): " + "; ".join(
                  f"depth {d}: " + ", ".join(f"{a} {_pm([r['nll'] for r in main[(a, d)]])}"
                                             for a in ens if main.get((a, d))) for d in depths)
              + "."]

    if len(summary["datasets"]) > 1 and sweep:
        L += ["", "## Data sources", "",
              f"Test error at depth {', '.join(map(str, cfg.sweep_depths))}, mean ± std over "
              f"{len(cfg.data_seeds)} dataset seeds x {cfg.seeds} initialisation seeds, each "
              "dataset split and tested on itself (`sources.csv`, `datasets.csv`, "
              "`sources.png`).", "",
              "| source | depth | " + " | ".join(cfg.sweep_arms)
              + "".join(f" | {a} / baseline" for a in cfg.sweep_arms if a != "baseline"
                        and "baseline" in cfg.sweep_arms) + " | budget-bound |",
              "|" + "---|" * (3 + len(cfg.sweep_arms)
                              + len([a for a in cfg.sweep_arms if a != "baseline"
                                     and "baseline" in cfg.sweep_arms]))]
        for src in cfg.sources:
            for d in cfg.sweep_depths:
                sel = [r for r in sweep if r["spec"]["source"] == src and r["spec"]["depth"] == d]
                if not sel:
                    continue
                by = {a: [r["test_error"] for r in sel if r["spec"]["arm"] == a]
                      for a in cfg.sweep_arms}
                stats = {a: _mean_std(v)[0] for a, v in by.items() if v}
                L.append(f"| {src} | {d} | " + " | ".join(_pm(by[a]) for a in cfg.sweep_arms)
                         + "".join(f" | {_ratio(stats, a)}" for a in cfg.sweep_arms
                                   if a != "baseline" and "baseline" in cfg.sweep_arms)
                         + f" | {_bound(sel)} |")
        L += ["", "| dataset | transitions | episodes | median episode length | train / val / "
              "test |", "|---|---|---|---|---|"]
        for dd in summary["datasets"]:
            L.append(f"| {dd['source']}/{dd['seed']} | {dd['transitions']} | {dd['episodes']} | "
                     f"{dd['median_episode_length']:g} | {dd['train']} / {dd['val']} / "
                     f"{dd['test']} |")

    groups = list(cfg.frames)
    L += ["", "## Equivariance error", "",
          "max over state dims of |F(phi_g x, psi_g u) - phi_g F(x, u)|, F the selected "
          f"checkpoint's next-state prediction in float64, on {cfg.equiv_states} test states x "
          f"{cfg.equiv_groups} random group elements; mean over those, seeds and depths. "
          "**In range**: real parameters (translations) drawn with the spread of the frame's "
          "gamma(x) over the training states (`cartan.nn.group_scale`), so the moved states "
          "stay within the data's range; **wide**: N(0, 1) in observation units (for parking "
          "100 m, outside the lot). Angles U(-pi, pi) in both (`equivariance.csv`).", "",
          "| arm | " + " | ".join(f"{g} group ({_frame_label(cfg.frames[g])}): in range, wide"
                                  for g in groups) + " |",
          "|" + "---|" * (1 + len(groups))]
    for a in arms:
        cells = []
        for g in groups:
            vals = [r["equivariance"][g] for d in depths for r in main.get((a, d), [])
                    if g in r["equivariance"]]
            cells.append("-" if not vals else
                         f"{_fmt(float(np.mean([v['in_range']['mean'] for v in vals])))}, "
                         f"{_fmt(float(np.mean([v['wide']['mean'] for v in vals])))}")
        L.append(f"| {a} | " + " | ".join(cells) + " |")

    d0 = depths[0]
    L += ["", f"## Per-component test error (depth {d0})", "",
          "Mean over seeds of the mean squared error of each state component "
          "(`per_component.csv` for every run).", "",
          "| component | " + " | ".join(arms) + " |", "|" + "---|" * (1 + len(arms))]
    for i, name in enumerate(state_names):
        L.append(f"| {name} | " + " | ".join(
            _fmt(float(np.mean([r["per_component"][i] for r in main[(a, d0)]])))
            if main.get((a, d0)) else "-" for a in arms) + " |")

    L += ["", "## Data efficiency", "", eff_md.rstrip(), "",
          "## Setup", "",
          f"- command: `{summary['command']}`",
          "- datasets: " + "; ".join(
              f"`{dd['path']}`" + (" (reused)" if dd["reused"] else
                                   f" (collected in {dd['collect_s']:.0f} s)")
              for dd in summary["datasets"]),
          f"- split by episode: {cfg.val_fraction:.0%} validation, {cfg.test_fraction:.0%} test "
          f"(split seed {cfg.split_seed})",
          "- frames: " + ", ".join(f"{g} = `{_frame_label(f)}`" for g, f in cfg.frames.items()),
          f"- timing: collection {tm['collect_s']:.0f} s, training {tm['train_wall_s']:.0f} s "
          f"wall with {tm['workers']} worker(s) ({tm['executor']} executor) on "
          f"{tm['cpu_count']} CPU(s), total {tm['total_s']:.0f} s",
          *_platform_line(summary.get("platform")),
          "", "Files: `runs.csv` (validation error at every evaluation of every run), "
          "`convergence.csv`, `rollout.csv`, `per_component.csv`, `equivariance.csv`, "
          "`datasets.csv`, `sources.csv`, `data_efficiency.csv`/`.md`/`.png`, "
          "`learning_curves.png`, `rollout.png`, `sources.png`, `summary.json`, `models/`.", ""]
    return "\n".join(L)


def _platform_line(p: dict | None) -> list[str]:
    """The platform (``summary["platform"]``, cartan.harness.machine) in one Setup line."""
    if not p:
        return []
    v = p.get("versions") or {}
    cpu = p.get("cpu") or {}
    env = ", ".join(f"{k}={val}" for k, val in (p.get("environment") or {}).items())
    return [f"- platform: {cpu.get('model')} ({cpu.get('vendor')}), torch CPU capability "
            f"{p.get('torch_cpu_capability')}, numpy SIMD {' '.join(p.get('numpy_simd') or [])}"
            f"; torch {v.get('torch')}, numpy {v.get('numpy')}, mujoco {v.get('mujoco')}, "
            f"gymnasium {v.get('gymnasium')}; {(p.get('threads') or {}).get('torch')} torch "
            f"thread(s) per run" + (f"; {env}" if env else "")
            + " (results are bit-identical only on the same platform: docs/results.md)"]


def _summary_json(summary: dict, results: list[dict]) -> dict:
    s = dict(summary)
    keys = ("label", "spec", "n_train", "n_val", "n_test", "parameters", "test_error",
            "best_val", "best_update", "stopped_update", "stop_reason", "budget_bound", "nll",
            "rollout", "per_component", "train_s", "equivariance", "model", "final")
    s["runs"] = [{k: r[k] for k in keys} for r in results]
    return s
