"""``report``: compare runs, grouped by their config label, as markdown, JSON and PNG curves.

A run is a training run directory (``config.json`` + ``metrics.parquet``, and ``eval.json`` once
``llm4marl eval`` has seen it) or an evaluation-only directory (``eval.json`` alone: the teacher or
the scripted chooser evaluated by ``llm4marl eval --teacher/--oracle --out DIR``). Runs of one env
with the same label are seeds of one group; a group's figure is the mean over its seeds (steps to a
level: the median, a seed that never got there counting as never).

Columns (per group): seeds; AULC of the training return curve and its normalised value (the
paper's metric, :mod:`llm4marl.distill.metrics`); cumulative training reward; env steps to 50/80/90 %
training success (over the episodes of the last 5 iterations, at least 20 episodes); final
training success (over the episodes of the last 10 iterations) and training success at the end
(the mean of the last 3 iterations' own rates, an iteration in which no episode ended counting as 0:
a collapse in the last iterations, when the policy stops finishing episodes, shows here where the
episode-weighted final figure hides it); eval success rate (greedy, with the seeds' spread) and eval
mean return; the share of teacher-taught agent-steps whose situation had a label (while lambda > 0).
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from llm4marl.datasets.files import atomic_write, atomic_write_bytes
from llm4marl.distill import metrics as M
from llm4marl.envs import resolve
from llm4marl.errors import UserError

LEVELS = (0.5, 0.8, 0.9)
FINAL_ITERATIONS = 10
END_ITERATIONS = 3  # "training success at the end": each of the last iterations counts once
MIN_EPISODES = 20  # a training success rate (steps to a level, the curves) is over at least this many episodes


def max_return(env_id: str, env_kwargs: dict[str, Any] | None = None) -> float:
    """The best return an episode can earn (mean over agents): 1 per success, LockedHallway 1 per room."""
    spec = resolve(env_id)
    kwargs = spec.kwargs(**(env_kwargs or {}))
    return float(kwargs.get("num_rooms", 1)) if spec.family == "lockedhallway" else 1.0


@dataclass
class Run:
    path: Path
    env: str
    label: str
    config: dict[str, Any] | None
    metrics: list[dict[str, float]] = field(default_factory=list)
    evals: list[dict[str, Any]] = field(default_factory=list)

    def eval_of(self, mode: str) -> dict[str, Any] | None:
        return next((e for e in self.evals if e["mode"] == mode), None)


def load_run(path: Path) -> Run:
    from llm4marl.distill.evaluate import run_label
    from llm4marl.distill.runs import CONFIG, EVAL_FILE, read_metrics

    path = Path(path)
    evals = json.loads((path / EVAL_FILE).read_text())["results"] if (path / EVAL_FILE).is_file() else []
    if (path / CONFIG).is_file():
        config = json.loads((path / CONFIG).read_text())
        rows = read_metrics(path)
        return Run(path, resolve(config["env"]).id, run_label(config), config, rows, evals)
    if evals:
        return Run(path, evals[0]["env"], evals[0]["label"], None, [], evals)
    raise UserError(f"{path} is neither a training run (no config.json) nor an evaluation (no eval.json).")


def run_figures(run: Run) -> dict[str, float]:
    """One run's figures (NaN where it has no training curve or no evaluation)."""
    out: dict[str, float] = {}
    if run.metrics:
        x = [r["env_steps"] for r in run.metrics]
        ret = [r["mean_return"] for r in run.metrics]
        success = [r["success_rate"] for r in run.metrics]
        top = max_return(run.env, (run.config or {}).get("env_kwargs"))
        out["aulc"] = M.aulc(x, ret)
        out["normalised_aulc"] = M.normalised_aulc(x, ret, top)
        finished = [r["episodes"] for r in run.metrics]
        out["cumulative_reward"] = M.cumulative_reward(ret, finished)
        for level in LEVELS:
            out[f"steps_to_{round(level * 100)}"] = M.steps_to(x, success, level, episodes=finished,
                                                               min_episodes=MIN_EPISODES)
        last = zip(success[-FINAL_ITERATIONS:], finished[-FINAL_ITERATIONS:], strict=True)
        tail = [(s, n) for s, n in last if n > 0 and not math.isnan(s)]
        out["final_success"] = (float(sum(s * n for s, n in tail) / sum(n for _, n in tail)) if tail
                                else math.nan)  # over the episodes the last iterations finished
        out["end_success"] = end_success(success, finished)
        out["env_steps"] = float(x[-1])
        cfg = run.config or {}
        per_iteration = cfg.get("num_envs", 16) * cfg.get("rollout_steps", 128)
        out["train_seconds"] = float(sum(per_iteration / r["sps"] for r in run.metrics if r["sps"] > 0))
        taught = [r["label_hit_rate"] for r in run.metrics if r["teacher_coef"] > 0 and not math.isnan(
            r["label_hit_rate"])]
        if taught:
            out["label_hit_rate"] = float(np.mean(taught))
    for mode in ("greedy", "sampled"):
        e = run.eval_of(mode)
        if e is not None:
            out[f"eval_success_{mode}"] = e["success_rate"]
            out[f"eval_return_{mode}"] = e["mean_return"]
    return out


def end_success(success: Sequence[float], episodes: Sequence[float], iterations: int = END_ITERATIONS) -> float:
    """The mean over the last ``iterations`` iterations of each one's training success rate, an iteration
    that finished no episode counting as 0 (none succeeded in it).

    The episode-weighted final success weighs an iteration by the episodes it finished, so when a
    policy collapses in the last iterations and stops finishing episodes (170 an iteration before,
    0-3 after) the good iterations before it outweigh the collapse; counted once each they do not."""
    tail = [s if n > 0 and not math.isnan(s) else 0.0
            for s, n in zip(success[-iterations:], episodes[-iterations:], strict=True)]
    return float(np.mean(tail)) if tail else math.nan


def _mean(values: Sequence[float]) -> float:
    live = [v for v in values if not math.isnan(v)]
    return float(np.mean(live)) if live else math.nan


SPREAD = ("end_success", "eval_success_greedy", "eval_success_sampled")  # shown with the seeds' range


def group_figures(runs: Sequence[Run]) -> dict[str, Any]:
    per_seed = [run_figures(r) for r in runs]
    keys = sorted({k for f in per_seed for k in f})
    out: dict[str, Any] = {"env": runs[0].env, "label": runs[0].label, "seeds": len(runs),
                           "runs": [str(r.path) for r in runs]}
    for k in keys:
        values = [f.get(k, math.nan) for f in per_seed]
        if k.startswith("steps_to_"):
            out[k] = M.median_steps(values)
            out[k + "_reached"] = sum(not math.isnan(v) for v in values)
        else:
            out[k] = _mean(values)
            live = [v for v in values if not math.isnan(v)]
            if k in SPREAD and len(live) > 1:
                out[k + "_min"], out[k + "_max"] = min(live), max(live)
        out[k + "_per_seed"] = values
    return out


def _fmt(v: Any, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    if isinstance(v, float):
        return f"{v:,.0f}" if abs(v) >= 1000 else f"{v:.{digits}f}"
    return str(v)


COLUMNS = (  # (header, key)
    ("seeds", "seeds"), ("AULC (training)", "aulc"), ("normalised AULC", "normalised_aulc"),
    ("cumulative training reward", "cumulative_reward"), ("steps to 50 %", "steps_to_50"),
    ("steps to 80 %", "steps_to_80"), ("steps to 90 %", "steps_to_90"), ("final training success", "final_success"),
    ("training success at the end", "end_success"),
    ("eval success (greedy)", "eval_success_greedy"), ("eval return (greedy)", "eval_return_greedy"),
    ("eval success (sampled)", "eval_success_sampled"), ("label hit rate", "label_hit_rate"),
)


def cell(group: dict[str, Any], key: str) -> str:
    v = group.get(key, math.nan)
    if key.startswith("steps_to_"):
        reached = group.get(key + "_reached", 0)
        return "–" if key not in group else f"{_fmt(v)} ({reached}/{group['seeds']})"
    if key in SPREAD and key + "_min" in group:
        return f"{_fmt(v, 2)} [{_fmt(group[key + '_min'], 2)}, {_fmt(group[key + '_max'], 2)}]"
    return _fmt(v)


def markdown(groups: Sequence[dict[str, Any]], extra_columns: Sequence[tuple[str, str]] = ()) -> str:
    columns = [*COLUMNS, *extra_columns]
    lines = []
    for env in dict.fromkeys(g["env"] for g in groups):
        lines += [f"### {env}", "", "| run | " + " | ".join(h for h, _ in columns) + " |",
                  "|---|" + "---:|" * len(columns)]
        for g in (g for g in groups if g["env"] == env):
            lines.append(f"| {g['label']} | " + " | ".join(cell(g, k) for _, k in columns) + " |")
        lines.append("")
    lines += ["Steps to a level: median over seeds of the first env step where training success (over the episodes "
              "finished in the last 5 iterations, at least 20) reaches it; (k/n): seeds that got there. "
              "Final training success: over the episodes of the last 10 iterations; at the end: the mean of the "
              "last 3 iterations' rates, an iteration that finished no episode counting as 0. "
              "Training success at the end and eval success: mean over seeds [lowest, highest seed]. "
              "Normalised AULC: training return curve, area / (max return × steps).", ""]
    return "\n".join(lines)


def plot(groups: Sequence[tuple[dict[str, Any], Sequence[Run]]], path: Path, smooth: int = 5) -> None:
    """Success rate and return against env steps: the seeds' mean and their range, one line a group."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    for group, runs in groups:
        trained = [r for r in runs if r.metrics]
        if not trained:
            continue
        grid = np.asarray([row["env_steps"] for row in max(trained, key=lambda r: len(r.metrics)).metrics])
        for ax, key in zip(axes, ("success_rate", "mean_return"), strict=True):
            curves = []
            for r in trained:
                x = np.asarray([row["env_steps"] for row in r.metrics])
                y = M.smooth([row[key] for row in r.metrics], smooth, [row["episodes"] for row in r.metrics],
                             MIN_EPISODES)
                ok = ~np.isnan(y)
                curves.append(np.interp(grid, x[ok], y[ok], right=np.nan) if ok.sum() > 1 else np.full(len(grid),
                                                                                                          np.nan))
            stack = np.vstack(curves)
            with warnings.catch_warnings():  # columns where every seed is NaN stay NaN (a gap)
                warnings.simplefilter("ignore", RuntimeWarning)
                mean, lo, hi = np.nanmean(stack, 0), np.nanmin(stack, 0), np.nanmax(stack, 0)
            (line,) = ax.plot(grid, mean, label=f"{group['label']} (n={len(trained)})")
            if len(trained) > 1:
                ax.fill_between(grid, lo, hi, color=line.get_color(), alpha=0.15, linewidth=0)
    env = groups[0][0]["env"]
    from matplotlib.ticker import FuncFormatter

    steps = FuncFormatter(lambda v, _: f"{v / 1e6:g}M" if v >= 1e6 else f"{v / 1e3:g}k" if v else "0")
    for ax, title in zip(axes, ("training success rate", "training return (mean over agents)"), strict=True):
        ax.set_xlabel("env steps")
        ax.xaxis.set_major_formatter(steps)
        ax.set_title(f"{env}: {title}")
        ax.grid(alpha=0.3)
    axes[0].set_ylim(-0.02, 1.02)
    axes[0].legend(loc="lower right", fontsize=8)
    fig.text(0.5, -0.01, f"mean over seeds (line) and range (band); each seed over the episodes of its last {smooth} "
             f"iterations (at least {MIN_EPISODES} episodes)",
             ha="center", fontsize=8)
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png"))
    plt.close(fig)


@dataclass
class Report:
    groups: list[dict[str, Any]]
    markdown: str
    pngs: list[Path]


def report(paths: Sequence[Path], out: Path, title: str = "llm4marl report",
           extra: dict[tuple[str, str], dict[str, Any]] | None = None,
           extra_columns: Sequence[tuple[str, str]] = ()) -> Report:
    """Write ``out/report.md``, ``out/report.json`` and ``out/curves-<env>.png``. ``extra`` adds figures to
    groups by (env, label), shown under ``extra_columns`` ((header, key) pairs)."""
    if not paths:
        raise UserError("report needs at least one run directory.")
    runs = [load_run(Path(p)) for p in paths]
    grouped: dict[tuple[str, str], list[Run]] = {}
    for r in runs:
        grouped.setdefault((r.env, r.label), []).append(r)
    groups = []
    for key, members in grouped.items():
        g = group_figures(members)
        g.update((extra or {}).get(key, {}))
        groups.append(g)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create {out} ({e.strerror}).") from None
    text = f"# {title}\n\n" + markdown(groups, extra_columns)
    atomic_write_bytes(out / "report.md", text.encode())
    atomic_write_bytes(out / "report.json", (json.dumps(_plain(groups), indent=2) + "\n").encode())
    pngs = []
    for env in dict.fromkeys(g["env"] for g in groups):
        members = [(g, grouped[(g["env"], g["label"])]) for g in groups if g["env"] == env]
        if any(r.metrics for _, rs in members for r in rs):
            path = out / f"curves-{env}.png"
            plot(members, path)
            pngs.append(path)
    return Report(groups, text, pngs)


def _plain(v: Any) -> Any:
    """JSON-safe: NaN -> null (strict JSON has no NaN), numpy scalars -> Python."""
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v
