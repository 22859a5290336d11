"""The report of `sculptbot eval sculpt`: README.md (Tables II and III in simulation) and two PNGs, rebuilt
from runs.jsonl (and the result clouds in clouds/) each time, so a partial evaluation gives a partial,
honest report: every cell says how many runs it holds."""
from __future__ import annotations

import os
import textwrap
import time
from collections import defaultdict

import numpy as np

from sculptbot.interfaces.chamfer import CD_NAME
from sculptbot.runtime.files import atomic_write


def _ms(values, digits: int = 2) -> str:
    """mean ± std (population std over the runs)."""
    v = np.asarray(values, float)
    return f"{v.mean():.{digits}f} ± {v.std():.{digits}f}" if len(v) else "–"


def _order(values, preferred):
    return [v for v in preferred if v in values] + sorted(set(values) - set(preferred))


def _with_shape_scores(folder: str, rows: list[dict]) -> None:
    """Runs recorded before the IoU and height error existed get them from their stored result cloud."""
    from sculptbot.apps.commands.eval_sculpt_setup import cloud_name
    from sculptbot.interfaces.shape_metrics import shape_scores
    from services.planner.targets import load_target
    for r in rows:
        if "iou" not in r:
            path = os.path.join(folder, "clouds", cloud_name(r["target"], r["method"], r["seed"]))
            if os.path.exists(path):
                r.update(shape_scores(np.load(path), load_target(r["target"])))
    # Every run of a target starts from the same observed cylinder (camera noise restarts with the reset):
    # a run recorded without its start scores takes those of a run that has them.
    start = {r["target"]: {k: r[k] for k in ("initial_iou", "initial_height_error_mm")}
             for r in rows if "initial_iou" in r}
    for r in rows:
        if "initial_iou" not in r and r["target"] in start:
            r.update(start[r["target"]])


def _table(lines, title, targets, methods, cell, key, fmt) -> None:
    lines += [f"### {title}", "", "| target | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
    for t in targets:
        cells = []
        for m in methods:
            vals = [key(r) for r in cell[(t, m)] if key(r) is not None]
            cells.append(f"{fmt(vals)} (n={len(vals)})" if vals else "–")
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
    lines.append("")


def write_report(folder: str, runs: dict, command: str) -> str:
    from sculptbot.apps.commands.eval_sculpt_setup import METHODS, TARGETS
    from sculptbot.apps.commands.eval_sculpt_setup import mixed_settings
    from services.planner.targets import NAMES, reachable_floors
    mixed = mixed_settings(runs)
    if mixed:   # a cell averages its runs: never over two settings (the command refuses such a folder first)
        raise ValueError(f"{folder}: runs of different settings ({'; '.join(mixed)}); a report holds one setting")
    rows = list(runs.values())
    _with_shape_scores(folder, rows)
    floors = reachable_floors()
    methods = _order({r["method"] for r in rows}, METHODS)
    cell = defaultdict(list)
    for r in rows:
        cell[(r["target"], r["method"])].append(r)
    lines = ["# Sculpting experiments in simulation (the paper's Tables II and III, and reachable targets)", "",
             f"This page: `{command}`, {time.strftime('%Y-%m-%d %H:%M')}, from {len(rows)} runs in runs.jsonl "
             "(rebuild: `sculptbot eval sculpt --report-only`; how the runs were made: the notes below)."
             + "".join(f" Planner options of every method: `{o}`." for o in sorted({r.get("planner_options") or "" for r in rows}) if o)
             + "".join(f" Episodes end on the observation: `--patience {p}` with `--keep-going`." for p in
                       sorted({r["patience"] for r in rows if r.get("keep_going")})),
             "",
             "Each run: the start cylinder, then observe (four simulated cameras, fusion), plan and grasp until the "
             "planner stops or 16 grasps. Methods are PLANNER/DATA: the planner, scored by the dynamics model "
             "trained on the random data (`random-data`), on demonstrations (`demo-data`), or on the 2000 random "
             "transitions of data/random_2k with a predictor twice as wide (`random2k-w96`), or on those and the 400 "
             "outline grasps of data/rim_400 (`random2k-rim-w96`; `random2k-rim-w128`: 2.7 times as wide), and the "
             "600 full-height squeezes of data/squeeze_600 (`random2k-rim-squeeze-w128`), or the 280 on-policy "
             "grasps of data/onpolicy_r2.npz (`random2k-rim-dagger2-w128`). "
             "`geometric`: the "
             "paper's Algorithm 1 (35 candidates); `random`: random shooting (2500); both one-step MPC with the "
             "paper's stop rule. `cem`: cross-entropy refinement (1500 scored); `horizon`: two grasps ahead "
             "(1200 + 4 x 300 scored); `cem-rim`: cem with half its first candidates on the clay's outline and "
             "its 48 best re-scored from three turned views; all three stop when the predicted gain is below "
             "the observation noise (services/planner/planners.py). `oracle`: the model's 5 best candidates "
             "simulated by the world; `oracle-rim`: the same with 1000 outline grasps added to its pool; "
             "`oracle-extent`: and 300 squeezes to the target's widths; `oracle-ahead`: oracle-extent two grasps "
             "deep in the world; `oracle-cem`: oracle-extent refined in the world around its best outcomes "
             "(10 more grasps simulated); an oracle shortlists with the random-data "
             "model unless its method names another (ORACLE/DATA). "
             f"CD: {CD_NAME}, observed on the fused cloud, every point. IoU: top-view silhouette intersection "
             "over union with the target; height error: mean top-height difference over both footprints, mm "
             "(sculptbot/interfaces/shape_metrics.py). Mean ± std over seeds (n = runs).", ""]
    ideal = [t for t in _order({r["target"] for r in rows}, TARGETS) if not t.startswith("reachable/")]
    users = "" if set(ideal) <= set(NAMES) else " and users' files"
    sets = [(f"Library targets{users} (ideal solids; their best reachable CD is unknown)", ideal),
            ("Reachable targets (made by at most 8 simulated grasps; best CD = the observation floor)",
             [t for t in _order({r["target"] for r in rows}, TARGETS) if t.startswith("reachable/")])]
    for title, targets in sets:
        if not targets:
            continue
        here = [m for m in methods if any(cell[(t, m)] for t in targets)]
        lines += [f"## {title}", "", "| method | runs | grasps | final / start CD | IoU (start → final) | "
                  "height error mm | seconds per run |" + (" final CD / floor |" if "Reachable" in title else ""),
                  "|---|---|---|---|---|---|---|" + ("---|" if "Reachable" in title else "")]
        for m in here:
            rs = [r for t in targets for r in cell[(t, m)]]
            if not rs:
                continue
            start_iou = [r["initial_iou"] for r in rs if "initial_iou" in r]
            row = (f"| {m} | {len(rs)} | {_ms([r['grasps'] for r in rs])} | "
                   f"{_ms([r['final_cd'] / r['initial_cd'] for r in rs])} | "
                   f"{_ms(start_iou) if start_iou else '–'} → {_ms([r['iou'] for r in rs if 'iou' in r])} | "
                   f"{_ms([r['height_error_mm'] for r in rs if 'height_error_mm' in r], 1)} | "
                   f"{_ms([r['seconds'] for r in rs], 0)} |")
            if "Reachable" in title:
                row += f" {_ms([r['final_cd'] / floors[r['target']] for r in rs if r['target'] in floors])} |"
            lines.append(row)
        lines.append("")
        _table(lines, "Final / start CD", targets, here, cell, lambda r: r["final_cd"] / r["initial_cd"], _ms)
        _table(lines, "Silhouette IoU", targets, here, cell, lambda r: r.get("iou"), _ms)
        _table(lines, "Grasps", targets, here, cell, lambda r: r["grasps"], _ms)
        if "Reachable" in title:
            lines += ["Observation floor of each reachable target (mean CD of fused observations of its own "
                      "clay): " + ", ".join(f"{t} {floors[t]:.5f}" for t in targets if t in floors) + ".", ""]
        tag = "reachable" if "Reachable" in title else "library"
        _bar_chart(folder, targets, here, cell, f"final_cd_{tag}.png")
        _shapes(folder, targets, here, cell, f"shapes_{tag}.png")
        lines += [f"![final CD per target and method](final_cd_{tag}.png)", "",
                  f"![top views, seed 0: colour is height](shapes_{tag}.png)", ""]
    notes = os.path.join(folder, "NOTES.md")
    if os.path.exists(notes):
        lines += [open(notes).read()]
    path = os.path.join(folder, "README.md")
    # Replaced whole (a full disk left a cut README and a 0-byte PNG where the last report was).
    def write(tmp: str) -> None:
        with open(tmp, "w") as fh:
            fh.write("\n".join(lines))
    atomic_write(path, write)
    return path


def _label(target: str) -> str:
    """A target as a chart names it: a user's file by its stem (a whole path would overprint its neighbours)."""
    return os.path.splitext(os.path.basename(target))[0] if os.path.splitext(target)[1] else target


def _bar_chart(folder, targets, methods, cell, name) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(max(8, 1.6 * len(targets)) + 3, 4.5))
    width = 0.8 / max(1, len(methods))
    # One colour per method: the default cycle has 10, and the main report compares more methods than that.
    colours = plt.get_cmap("tab20")(np.arange(len(methods)) % 20)
    for i, m in enumerate(methods):
        mean = [np.mean([r["final_cd"] for r in cell[(t, m)]]) if cell[(t, m)] else np.nan for t in targets]
        std = [np.std([r["final_cd"] for r in cell[(t, m)]]) if cell[(t, m)] else 0 for t in targets]
        ax.bar(np.arange(len(targets)) + i * width, mean, width, yerr=std, label=m, capsize=2, color=colours[i])
    start = [np.mean([r["initial_cd"] for m in methods for r in cell[(t, m)]] or [np.nan]) for t in targets]
    ax.plot(np.arange(len(targets)) + 0.4 - width / 2, start, "k_", markersize=30, label="start (cylinder)")
    ax.set_xticks(np.arange(len(targets)) + 0.4 - width / 2, [_label(t) for t in targets])
    ax.set_ylabel("final CD (dm^2)")
    ax.set_title(f"final CD per target and method: mean over seeds, the bar's line one std each way; black: "
                 f"the start\n{CD_NAME}", fontsize=9)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))   # beside the bars, not over them
    fig.tight_layout()
    atomic_write(os.path.join(folder, name), lambda tmp: fig.savefig(tmp, format="png", dpi=80))
    plt.close(fig)


def _shapes(folder, targets, methods, cell, name) -> None:
    """Top views: the target, then each method's result of its lowest seed."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from services.planner.targets import load_target
    fig, axes = plt.subplots(len(targets), len(methods) + 1, figsize=(2.4 * (len(methods) + 1), 2.4 * len(targets)),
                             squeeze=False, layout="constrained")
    from sculptbot.interfaces.shape_metrics import HALF_WINDOW, PIXEL, STAGE_TOP, STAGE_XY, silhouette
    # The target's outline drawn on every result: what a person compares by eye (the IoU in the title).
    edges = (np.arange(int(round(2 * HALF_WINDOW / PIXEL))) + 0.5) * PIXEL - HALF_WINDOW
    dots = None
    for i, t in enumerate(targets):
        target = load_target(t)
        outline = silhouette(target).T.astype(float)   # rows y, columns x, as contour wants
        panels = [("target " + _label(t), target, None)] + [(m, *_cloud(folder, t, m, cell)) for m in methods]
        for j, (title, pts, iou) in enumerate(panels):
            ax = axes[i, j]
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_xlim(53, 67)
            ax.set_ylim(-7, 7)
            ax.set_aspect("equal")
            if iou is not None:
                title += f"\nIoU {iou:.2f}"
            ax.set_title(title, fontsize=7)
            if pts is not None:
                pts = pts[np.argsort(pts[:, 2], kind="stable")]   # seen from above: the top drawn last
                dots = ax.scatter(pts[:, 0] * 100, pts[:, 1] * 100, s=0.5, c=(pts[:, 2] - STAGE_TOP) * 1000,
                                  cmap="viridis", vmin=0, vmax=52.5)
            if j:
                ax.contour((STAGE_XY[0] + edges) * 100, (STAGE_XY[1] + edges) * 100, outline, levels=[0.5],
                           colors="red", linewidths=0.6)
    if dots is not None:
        fig.colorbar(dots, ax=axes, label="height above the stage, mm", shrink=0.5)
    # Wrapped to the figure's width (about 12 characters an inch at 9 pt): one method's figure cut it off.
    fig.suptitle(textwrap.fill("top views: each target, then each method's result of its lowest seed; red: the "
                               "target's outline", int(12 * 2.4 * (len(methods) + 1))), fontsize=9)
    atomic_write(os.path.join(folder, name), lambda tmp: fig.savefig(tmp, format="png", dpi=70))
    plt.close(fig)


def _cloud(folder, target, method, cell):
    """(result cloud, its IoU) of the method's lowest seed on the target, or (None, None)."""
    from sculptbot.apps.commands.eval_sculpt_setup import cloud_name
    rs = sorted(cell[(target, method)], key=lambda r: r["seed"])
    if not rs:
        return None, None
    path = os.path.join(folder, "clouds", cloud_name(target, method, rs[0]["seed"]))
    return (np.load(path) if os.path.exists(path) else None), rs[0].get("iou")
