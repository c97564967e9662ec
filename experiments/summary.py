"""The tables on today's defaults in one view: env steps to 90 % training success per env and teacher.

    python experiments/summary.py          # reads docs/results/<table>/report.json, writes docs/results/summary/

Reads the reports of the tables run on ``llm4marl train``'s defaults with nothing pinned
(experiments/marl-defaults.toml, table1-defaults.toml) and writes ``summary.md`` (one row per env:
each teacher's median env steps to 90 % training success, as a fraction of plain MAPPO/PPO at its
best, with normalised AULC and greedy / sampled eval success) and ``summary.png`` (the same, per
seed). Nothing is trained; a table not run yet is left out with a line saying so. Plain MAPPO/PPO
"at its best" is whichever of its settings reaches 90 % on more seeds, then sooner (MAPPO: its
defaults, 5 x 1, and 15 x 4 epochs x minibatches; PPO: 5 x 4 on today's defaults and 5 x 4 with the
`gru` actor and MAPPO's critic, table1-student-5x4's, the same datasets, seeds and budget): each
baseline with its own best settings. Where a table's row was run on a setting the defaults have since
left, the row of the table run on the new default stands in for it (``SUPERSEDED``; the sources line
names it).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]

#: (column, its row label in each table); a table's rows not named here are not summarised
COLUMNS = ("plain at its best", "uniform-options", "full-state chooser", "local chooser", "LLM, round 1",
           "LLM + debate")
PLAIN = {"marl-defaults": ("MAPPO (15x4 epochs)", "MAPPO"),
         "table1-defaults": ("PPO (5x4 epochs)",)}
TAUGHT = {
    "marl-defaults": {"uniform-options": "MAPPO+uniform-options", "full-state chooser": "MAPPO+oracle",
                      "local chooser": "MAPPO+oracle-local", "LLM, round 1": "MAPPO+LLM (1 round)",
                      "LLM + debate": "MAPPO+LLM+MAD (2 rounds)"},
    "table1-defaults": {"uniform-options": "PPO+uniform-options", "full-state chooser": "PPO+oracle",
                        "LLM, round 1": "PPO+LLM"},  # one agent: no debate; the local chooser is the chooser
}
#: plain rows of earlier tables (same datasets, seeds and budget, older defaults) that count as the plain
#: baseline's own settings too: PPO with the gru actor and MAPPO's critic at 5 x 4 learnt SimpleDoorKey
#: sooner than PPO does on today's defaults
EARLIER_PLAIN = {"table1-defaults": (("table1-student-5x4", "PPO"),)}
#: rows of another table that stand in for a column of one env, where the table's own row was run on a
#: setting the defaults have since left (same dataset, seeds, budget and student): its LockedHallway-2Rooms
#: LLM rows were labelled with kshot, and since 2026-12-24 ``label --prompt auto``, the default, picks the
#: built-in LockedHallway examples there (experiments/marl-defaults-lh2-lh-examples.toml); its LavaDoorKey
#: LLM row too, and since 2026-12-25 auto picks ``kshot-open-last-lava`` there
#: (experiments/table1-defaults-lava-auto.toml, the labels as they are)
SUPERSEDED = {("marl-defaults", "LockedHallway-2Rooms-v1"): {
    "LLM, round 1": ("marl-defaults-lh2-lh-examples", "MAPPO+LLM (1 round, LockedHallway examples)"),
    "LLM + debate": ("marl-defaults-lh2-lh-examples", "MAPPO+LLM+MAD (2 rounds, LockedHallway examples)")},
    ("table1-defaults", "LavaDoorKey-v1"): {
    "LLM, round 1": ("table1-defaults-lava-auto", "PPO+LLM (kshot-open-last-lava)")}}
#: why a cell is empty
EMPTY = {("table1-defaults", "local chooser"): "= chooser", ("table1-defaults", "LLM + debate"): "one agent"}


def _reached(g: dict[str, Any]) -> list[float]:
    return [s for s in g.get("steps_to_90_per_seed") or [] if s is not None]


def best_plain(rows: dict[str, dict[str, Any]], labels: tuple[str, ...]) -> dict[str, Any] | None:
    """The plain row that reaches 90 % on more seeds, then sooner, then with the larger AULC."""
    found = [rows[label] for label in labels if label in rows]
    if not found:
        return None
    return min(found, key=lambda g: (-len(_reached(g)), g.get("steps_to_90") or math.inf, -g["normalised_aulc"]))


def _k(steps: float | None) -> str:
    return "never" if steps is None else f"{steps / 1e3:.1f}k"


def steps_cell(g: dict[str, Any], base: dict[str, Any]) -> str:
    seeds = len(g["steps_to_90_per_seed"])
    got = len(_reached(g))
    steps = g.get("steps_to_90") if got * 2 > seeds else None  # the report's median: "never" if most never did
    where = _k(steps) + ("" if got == seeds else f" ({got}/{seeds})")
    if steps is not None and base.get("steps_to_90") and len(_reached(base)) * 2 > seeds and g is not base:
        where += f" = **{steps / base['steps_to_90']:.2f}**"
    return where


#: the three tables: (title, what a cell shows)
TABLES = (
    ("env steps to 90 % training success: the median over seeds (seeds that got there, if not all) "
     "= its fraction of plain at its best", steps_cell),
    ("normalised AULC (the paper's metric; mean over seeds)", lambda g, base: f"{g['normalised_aulc']:.3f}"),
    ("eval success, greedy / sampled (mean over seeds, 100 fixed held-out episodes each)",
     lambda g, base: f"{g['eval_success_greedy']:.2f} / {g['eval_success_sampled']:.2f}"),
)


def _budget(steps: float) -> str:
    k = round(steps / 1e4) * 10
    return f"{k / 1000:g}M" if k >= 1000 else f"{k}k"


def summarise(results: Path) -> tuple[str, list[tuple[str, dict[str, dict[str, Any]]]]]:
    missing, per_env = [], []
    stand_ins: dict[str, dict[str, list[str]]] = {}  # table -> env -> the columns it stands in for
    for table in PLAIN:
        path = results / table / "report.json"
        if not path.is_file():
            missing.append(f"{table}: not run yet (python experiments/run.py experiments/{table}.toml)")
            continue
        groups = json.loads(path.read_text())
        for env in dict.fromkeys(g["env"] for g in groups):
            rows = {g["label"]: g for g in groups if g["env"] == env and "normalised_aulc" in g}
            labels = PLAIN[table]
            for other, label in EARLIER_PLAIN.get(table, ()):
                if (results / other / "report.json").is_file():
                    for g in json.loads((results / other / "report.json").read_text()):
                        if g["env"] == env and g["label"] == label:
                            name = f"{label}, {other}"
                            rows[name], labels = {**g, "label": name}, (*labels, name)
            base = best_plain(rows, labels)
            if base is None:
                continue
            shown = {COLUMNS[0]: base}
            for column in COLUMNS[1:]:
                if TAUGHT[table].get(column) in rows:
                    shown[column] = rows[TAUGHT[table][column]]
            for column, (other, label) in SUPERSEDED.get((table, env), {}).items():
                path = results / other / "report.json"
                found = [g for g in json.loads(path.read_text()) if g["env"] == env and g["label"] == label] \
                    if path.is_file() else []
                if found:
                    shown[column] = found[0]
                    stand_ins.setdefault(other, {}).setdefault(env, []).append(column)
                else:
                    missing.append(f"{other}: no {label!r} row on {env} yet, so {table}'s own row stands "
                                   f"(python experiments/run.py experiments/{other}.toml)")
            per_env.append((env, shown, table))
    out = []
    for title, show in TABLES:
        out += [f"**{title}**", "", "| env (budget, seeds) | " + " | ".join(COLUMNS) + " |",
                "|---" + "|---:" * len(COLUMNS) + "|"]
        for env, shown, table in per_env:
            base = shown[COLUMNS[0]]
            cells = [show(shown[c], base) if c in shown else EMPTY.get((table, c), "–") for c in COLUMNS]
            cells[0] += f" ({base['label']})" if show is steps_cell else ""
            out.append(f"| {env} ({_budget(base['env_steps'])}, {len(base['steps_to_90_per_seed'])}) | "
                       + " | ".join(cells) + " |")
        out.append("")
    sources = [f"[{t}](../{t}/report.md)" for t in PLAIN if (results / t / "report.json").is_file()]
    sources += [f"[{t}](../{t}/report.md) (" + "; ".join(f"{env}: {' and '.join(c)}" for env, c in where.items()) + ")"
                for t, where in stand_ins.items()]
    out.append("Sources: " + ", ".join(sources) + " (`python experiments/summary.py`).")
    out += [f"- {m}" for m in missing]
    return "\n".join(out) + "\n", [(env, shown) for env, shown, _ in per_env]


def plot(per_env: list[tuple[str, dict[str, dict[str, Any]]]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    from llm4marl.datasets.files import atomic_write

    colours = dict(zip(COLUMNS, ("grey", "tab:blue", "tab:green", "tab:olive", "tab:red", "tab:orange"), strict=True))
    fig, axes = plt.subplots(1, len(per_env), figsize=(max(9.0, 3.2 * len(per_env)), 4.2), squeeze=False)
    for ax, (env, shown) in zip(axes[0], per_env, strict=True):
        budget = shown[COLUMNS[0]]["env_steps"]
        for i, column in enumerate(c for c in COLUMNS if c in shown):
            g = shown[column]
            seeds = g["steps_to_90_per_seed"]
            got = _reached(g)
            median = g.get("steps_to_90") if len(got) * 2 > len(seeds) else None
            never_median = median is None
            ax.bar(i, budget if never_median else median, color=colours[column], alpha=0.25 if never_median else 0.8,
                   hatch="//" if never_median else None, label=column)
            ax.scatter([i] * len(got), got, s=12, color="black", zorder=3)
            never = len(seeds) - len(got)
            if never:
                ax.scatter([i] * never, [budget] * never, marker="x", s=30, color="black", zorder=3)
        ax.set_title(env.replace("-v1", ""), fontsize=9)
        ax.set_xticks([])
        ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v / 1e3:g}k"))
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].set_ylabel("env steps to 90 % training success")
    handles = {h.get_label(): h for ax in axes[0] for h in ax.get_legend_handles_labels()[0]}
    fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=3, fontsize=8,
               frameon=False)
    fig.suptitle("llm4marl train's defaults, nothing pinned: bars the median, dots single seeds, "
                 "x a seed that never got there (hatched: most never did)", fontsize=9)
    fig.tight_layout(rect=(0, 0.12, 1, 0.95))
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", type=Path, default=ROOT / "docs" / "results", help="where the tables' reports are")
    parser.add_argument("--out", type=Path, default=None, help="default: <results>/summary")
    args = parser.parse_args()
    out = args.out or args.results / "summary"
    out.mkdir(parents=True, exist_ok=True)
    markdown, per_env = summarise(args.results)
    from llm4marl.datasets.files import atomic_write_bytes

    head = "# The tables on today's defaults\n\n![](summary.png)\n\n"
    atomic_write_bytes(out / "summary.md", (head + markdown).encode())
    if per_env:
        plot(per_env, out / "summary.png")
    print(markdown + f"wrote {out}")


if __name__ == "__main__":
    sys.exit(main())
