"""The report of `sculptbot eval sculpt`: README.md (Tables II and III in simulation) and two PNGs, rebuilt
from runs.jsonl (and the result clouds in clouds/) each time, so a partial evaluation gives a partial,
honest report: every cell says how many runs it holds."""
from __future__ import annotations

import os
import time
from collections import defaultdict

import numpy as np

from sculptbot.chamfer import CD_NAME


def _ms(values, digits: int = 2) -> str:
    """mean ± std (population std over the runs)."""
    v = np.asarray(values, float)
    return f"{v.mean():.{digits}f} ± {v.std():.{digits}f}" if len(v) else "–"


def _ms4(values) -> str:
    return _ms(values, 4)


def _order(values, preferred):
    return [v for v in preferred if v in values] + sorted(set(values) - set(preferred))


def write_report(folder: str, runs: dict, command: str) -> str:
    from sculptbot.commands.eval_sculpt import METHODS, TARGETS
    rows = list(runs.values())
    targets = _order({r["target"] for r in rows}, TARGETS)
    methods = _order({r["method"] for r in rows}, METHODS)
    cell = defaultdict(list)
    for r in rows:
        cell[(r["target"], r["method"])].append(r)
    lines = ["# Sculpting experiments in simulation (the paper's Tables II and III)", "",
             f"This page: `{command}`, {time.strftime('%Y-%m-%d %H:%M')}, from {len(rows)} runs in runs.jsonl "
             "(rebuild: `sculptbot eval sculpt --report-only`; how the runs were made: the notes below).", "",
             "Each run: the start cylinder, then observe (four simulated cameras, fusion), plan (one-step MPC) and "
             "grasp until the planner stops (no candidate beats the current CD) or 16 grasps. Methods: "
             "`geometric` (the paper's Algorithm 1, 35 candidates), `random` (random shooting, 2500), scored by "
             "the dynamics model trained on the random data (`random-data`) or on the oracle's demonstrations "
             "(`demo-data`); `oracle`: its candidates are simulated by the world itself (see the notes). "
             f"CD: {CD_NAME}, observed on the fused cloud, every point. Mean ± std over seeds (n = runs).", ""]
    for title, key, fmt in [("Final CD to the target", "final_cd", _ms4), ("Grasps", "grasps", _ms)]:
        lines += [f"## {title}", "", "| target | " + " | ".join(methods) + " |",
                  "|---|" + "---|" * len(methods)]
        for t in targets:
            cells = []
            for m in methods:
                rs = cell[(t, m)]
                cells.append(f"{fmt([r[key] for r in rs])} (n={len(rs)})" if rs else "–")
            lines.append(f"| {t} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["## Over all targets (Table III)", "",
              "| method | runs | grasps | final CD | start CD | final / start CD | seconds per run |",
              "|---|---|---|---|---|---|---|"]
    for m in methods:
        rs = [r for r in rows if r["method"] == m]
        ratio = [r["final_cd"] / r["initial_cd"] for r in rs]
        lines.append(f"| {m} | {len(rs)} | {_ms([r['grasps'] for r in rs])} | {_ms4([r['final_cd'] for r in rs])} | "
                     f"{_ms4([r['initial_cd'] for r in rs])} | {_ms(ratio)} | {_ms([r['seconds'] for r in rs])} |")
    lines += ["", "![final CD per target and method](final_cd.png)", "",
              "![results of seed 0](shapes.png)", ""]
    notes = os.path.join(folder, "NOTES.md")
    if os.path.exists(notes):
        lines += [open(notes).read()]
    _bar_chart(folder, targets, methods, cell)
    _shapes(folder, targets, methods, cell)
    path = os.path.join(folder, "README.md")
    with open(path, "w") as fh:
        fh.write("\n".join(lines))
    return path


def _bar_chart(folder, targets, methods, cell) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(max(8, 1.6 * len(targets)), 4.5))
    width = 0.8 / max(1, len(methods))
    for i, m in enumerate(methods):
        mean = [np.mean([r["final_cd"] for r in cell[(t, m)]]) if cell[(t, m)] else np.nan for t in targets]
        std = [np.std([r["final_cd"] for r in cell[(t, m)]]) if cell[(t, m)] else 0 for t in targets]
        ax.bar(np.arange(len(targets)) + i * width, mean, width, yerr=std, label=m, capsize=2)
    start = [np.mean([r["initial_cd"] for m in methods for r in cell[(t, m)]] or [np.nan]) for t in targets]
    ax.plot(np.arange(len(targets)) + 0.4 - width / 2, start, "k_", markersize=30, label="start (cylinder)")
    ax.set_xticks(np.arange(len(targets)) + 0.4 - width / 2, targets)
    ax.set_ylabel("final CD (dm^2)")
    ax.set_title(CD_NAME, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(folder, "final_cd.png"), dpi=80)
    plt.close(fig)


def _shapes(folder, targets, methods, cell) -> None:
    """Top views: the target, then each method's result of its lowest seed."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from services.planner.targets import load_target
    fig, axes = plt.subplots(len(targets), len(methods) + 1, figsize=(2.4 * (len(methods) + 1), 2.4 * len(targets)),
                             squeeze=False)
    for i, t in enumerate(targets):
        for j, (name, pts) in enumerate([("target " + t, load_target(t))] + [(m, _cloud(folder, t, m, cell)) for m in methods]):
            ax = axes[i, j]
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_xlim(53, 67)
            ax.set_ylim(-7, 7)
            ax.set_aspect("equal")
            ax.set_title(name, fontsize=7)
            if pts is not None:
                ax.scatter(pts[:, 0] * 100, pts[:, 1] * 100, s=0.5, c=pts[:, 2], cmap="viridis", vmin=0.2275, vmax=0.28)
    fig.tight_layout()
    fig.savefig(os.path.join(folder, "shapes.png"), dpi=70)
    plt.close(fig)


def _cloud(folder, target, method, cell):
    rs = sorted(cell[(target, method)], key=lambda r: r["seed"])
    if not rs:
        return None
    path = os.path.join(folder, "clouds", f"{target}-{method.replace('/', '_')}-{rs[0]['seed']}.npy")
    return np.load(path) if os.path.exists(path) else None
