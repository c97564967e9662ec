"""Run one experiment table end to end: collect -> label -> train every method x seed -> eval -> report.

    python experiments/run.py experiments/table1.toml               # the paper's Table 1
    python experiments/run.py experiments/marl.toml --jobs 2        # the multi-agent table
    python experiments/run.py experiments/quality.toml              # teacher quality vs sample efficiency

An experiment file (TOML) names the envs, the seeds, the settings of each stage (``[collect]``,
``[label]``, ``[train]``, overridden per env by ``[env."<id>".collect]`` etc.) and the methods; see
the files beside this one. Everything is resumable: a rerun skips the stages and runs that are
complete and resumes the ones that are not, so an interrupted table costs only the iteration it
was in. Runs go to ``runs/<name>/``, the report (markdown, JSON, PNGs) to ``docs/results/<name>/``.

Teachers in the tables:
- ``labels``: the embedded LLM's labels of the env's dataset (``aggregate = "first"`` reads round 1
  alone, which is exactly the teacher without debate; ``"last"`` the debate's last round);
- ``uniform``, ``oracle``, ``oracle:P``: the controls of ``llm4marl train --teacher``;
- ``[[alone]]`` entries evaluate a teacher acting alone (``teacher = ...``) or the scripted chooser
  (``oracle = true``), with no training.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import math
import re
import sys
import time
import tomllib
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def slug(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "-", label).strip("-").lower()


# -- stage one and two, per env ------------------------------------------------------------------------
def stage(exp: dict[str, Any], env: str, name: str) -> dict[str, Any]:
    """A stage's settings for one env: the experiment's ``[name]``, then ``[env."<env>".name]``."""
    return {**exp.get(name, {}), **exp.get("env", {}).get(env, {}).get(name, {})}


def make_data(exp: dict[str, Any], env: str, runs: Path) -> tuple[Path, str | None]:
    from llm4marl.pipeline.collect import CollectConfig, collect
    from llm4marl.pipeline.label import LabelConfig, label

    data = runs / "data" / env
    t = time.perf_counter()
    result = collect(CollectConfig(env=env, out=data, **stage(exp, env, "collect")))
    print(f"[{env}] collect: {result.episodes_written} new episodes ({result.episodes_skipped} stored) "
          f"in {time.perf_counter() - t:.0f}s", flush=True)
    if not stage(exp, env, "label").get("enabled", True):
        return data, None
    t = time.perf_counter()
    settings = {k: v for k, v in stage(exp, env, "label").items() if k != "enabled"}
    lab = label(LabelConfig(data=data, **settings))
    print(f"[{env}] label: {lab.contexts_labelled} new contexts ({lab.contexts_done_before} labelled before), "
          f"{lab.llm_calls} LLM calls ({lab.reused} answers reused) in {time.perf_counter() - t:.0f}s", flush=True)
    return data, lab.teacher_id


# -- stage three, one job per (env, method, seed) ---------------------------------------------------------
def train_and_eval(cfg_json: dict[str, Any], episodes: int) -> tuple[str, float, float]:
    """Train (or resume, or skip when complete) one run, then evaluate it. Runs in a worker process."""
    import torch

    torch.set_num_threads(1)  # one core per run: the pool runs as many as there are cores
    cfg = run_config(cfg_json)
    out = cfg.out
    out.mkdir(parents=True, exist_ok=True)
    with open(out.parent / f".{out.name}.lock", "w") as lock:  # tables share runs: never train one twice at once
        fcntl.flock(lock, fcntl.LOCK_EX)
        return _train_and_eval(cfg, episodes)


def run_config(cfg_json: dict[str, Any]) -> Any:
    """One run's TrainConfig from the table's settings: today's defaults fill what the table leaves out."""
    from llm4marl.distill.train import TrainConfig

    unknown = set(cfg_json) - set(TrainConfig.__dataclass_fields__)
    if unknown:
        raise SystemExit(f"unknown [train] setting(s) {', '.join(sorted(unknown))} for {cfg_json['out']}")
    settings = {**cfg_json, "out": Path(cfg_json["out"])}
    if settings.get("labels") is not None:
        settings["labels"] = Path(settings["labels"])
    return TrainConfig(**settings)


def _train_and_eval(cfg: Any, episodes: int) -> tuple[str, float, float]:
    from llm4marl.distill.evaluate import EVAL_FILE, evaluate_run
    from llm4marl.distill.train import CONFIG, LATEST, METRICS, train

    out = cfg.out
    per = cfg.num_envs * cfg.rollout_steps
    total = math.ceil(cfg.total_steps / per)
    t = time.perf_counter()
    done = 0
    if (out / METRICS).is_file():
        import pyarrow.parquet as pq

        done = pq.read_metadata(out / METRICS).num_rows
    if done < total:
        train(cfg, resume=(out / LATEST).is_file() and (out / CONFIG).is_file())
    trained = time.perf_counter() - t
    t = time.perf_counter()
    if not (out / EVAL_FILE).is_file() or (out / EVAL_FILE).stat().st_mtime < (out / LATEST).stat().st_mtime:
        evaluate_run(out, episodes)
    return str(out), trained, time.perf_counter() - t


def alone_eval(env: str, entry: dict[str, Any], data: str | None, teacher_id: str | None, out: str,
               episodes: int) -> tuple[str, float, float]:
    from llm4marl.distill.evaluate import EVAL_FILE, evaluate_oracle, evaluate_teacher, save_results

    t = time.perf_counter()
    path = Path(out)
    if not (path / EVAL_FILE).is_file():
        if entry.get("oracle"):
            results = evaluate_oracle(env, episodes)
        else:
            kind = entry["teacher"]
            results = evaluate_teacher(env, Path(data) if kind == "labels" or entry.get("avoid_failures") else None,
                                       kind, episodes, teacher_id=teacher_id,
                                       avoid_failures=entry.get("avoid_failures", False),
                                       # filtered and no temperature: as ``train`` resolves it (the CLI's rule)
                                       temperature=entry.get("teacher_temperature",
                                                             None if entry.get("avoid_failures") else 1.0))
        results = [replace(r, label=entry["label"]) for r in results]
        save_results(path / EVAL_FILE, results, {"entry": entry})
    return out, 0.0, time.perf_counter() - t


# -- the teacher's agreement with the chooser, for the table --------------------------------------------
def agreements(exp: dict[str, Any], env: str, data: Path, teacher_id: str | None) -> dict[str, dict[str, float]]:
    """Per method label: the teacher's top-1 agreement with the scripted chooser and the mean
    probability it gives the chooser's option, per agent-step of the env's dataset. The chooser is
    ``[quality] chooser``: "full" (default) or "local" (``--teacher oracle-local``'s); the controls of
    the other chooser are left out (their agreement with this one is not known). Labels are measured
    as the student reads them: without the options ``avoid_failures`` takes out, then sharpened by the
    method's ``teacher_temperature`` where its ``sharpen_where`` says (``distill.teacher.reshape``)."""
    import duckdb

    from llm4marl.datasets.store import Dataset
    from llm4marl.distill.teacher import AUTO_TEMPERATURE, avoid, parse_teacher, reshape
    from llm4marl.pipeline.label import teacher_distributions
    from llm4marl.pipeline.outcomes import failing_options
    from llm4marl.pipeline.quality import local_targets, step_agreement

    chooser = exp.get("quality", {}).get("chooser", "full")
    ds = Dataset.open(data)
    targets = local_targets(ds) if chooser == "local" else None
    rows = f"read_parquet({ds.sql_glob('observations')})"
    inv_k = duckdb.sql(f"select avg(1.0 / len(options)) from {rows}").fetchall()[0][0]  # uniform's expected top-1
    train = exp.get("train", {})
    def setting(m: dict[str, Any], name: str) -> Any:
        return m.get(name, train.get(name))

    def avoids(m: dict[str, Any]) -> bool:  # TrainConfig's default: on for the LLM's labels, off for the controls
        on = setting(m, "avoid_failures")
        return m.get("teacher") == "labels" if on is None else on

    methods = [*exp.get("method", []), *exp.get("alone", [])]
    vetoes = failing_options(ds) if any(avoids(m) for m in methods) else {}
    out = {}
    for m in methods:
        kind = m.get("teacher")
        if kind is None or m.get("teacher_coef", 1.0) == 0:
            continue
        veto = vetoes if avoids(m) else {}
        if kind == "labels":
            if teacher_id is None:
                continue
            temperature = setting(m, "teacher_temperature")
            if temperature is None:  # TrainConfig's default (distill.teacher.taught_as)
                temperature = AUTO_TEMPERATURE if veto else 1.0
            where = setting(m, "sharpen_where") or "everywhere"
            labels = {k: (o, reshape(o, p, veto.get(k, frozenset()), temperature, where, bool(veto)))
                      for k, (o, p) in teacher_distributions(ds, m.get("teacher_id", teacher_id),  # a method's own
                                                             m.get("aggregate")).items()}
            a = step_agreement(labels, ds, targets)
            out[m["label"]] = {"teacher": kind, "teacher_top1": a.top1, "teacher_p_chooser": a.mean_p,
                               "avoid_failures": bool(veto)}
        elif kind == "uniform" and veto:  # uniform over what is left: its expected top-1 is its P
            table = {(cid, agent): (tuple(options), avoid(options, [1.0 / len(options)] * len(options),
                                                           veto.get((cid, agent), frozenset())))
                     for cid, agent, options in duckdb.sql(f"select distinct context_id, agent, options "
                                                           f"from {rows}").fetchall()}
            a = step_agreement(table, ds, targets)
            out[m["label"]] = {"teacher": kind, "teacher_top1": a.mean_p, "teacher_p_chooser": a.mean_p,
                               "avoid_failures": True}
        else:
            source, p = parse_teacher(kind)
            if source == {"full": "oracle-local", "local": "oracle"}[chooser]:  # the other chooser's control
                continue
            p = 0.0 if kind == "uniform" else p
            out[m["label"]] = {"teacher": kind, "teacher_top1": 1.0 if p > 0 else inv_k,
                               "teacher_p_chooser": p + (1 - p) * inv_k}
    return out


#: the LLM rows' colours on the quality plot (the controls' curve is tab:blue)
LLM_COLOURS = ("tab:red", "tab:orange", "tab:purple", "tab:green", "tab:brown", "tab:pink", "tab:olive")


def quality_plot(groups: list[dict[str, Any]], path: Path, chooser: str = "full") -> None:
    """Steps to 90 % and normalised AULC against the teacher's probability on the chooser's option."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from llm4marl.datasets.files import atomic_write

    trained = [g for g in groups if "normalised_aulc" in g]  # not the teachers evaluated alone
    controls = sorted((g for g in trained if g.get("teacher") not in (None, "labels") and not g.get("avoid_failures")),
                      key=lambda g: g["teacher_p_chooser"])
    llm = [g for g in trained if g.get("teacher") == "labels" or g.get("avoid_failures")]  # each a point of its own
    legend_rows = math.ceil((len(llm) + 2) / 2)  # the LLM rows, the controls' curve, the baseline; two columns
    fig, axes = plt.subplots(1, 2, figsize=(11, 4 + 0.2 * legend_rows))
    base = next((g for g in trained if g.get("teacher") is None), None)
    for ax, key, title in ((axes[0], "steps_to_90", "env steps to 90 % training success (median)"),
                           (axes[1], "normalised_aulc", "normalised AULC (mean)")):
        xs = [g["teacher_p_chooser"] for g in controls]
        ys = [g.get(key, math.nan) for g in controls]
        ax.plot(xs, ys, "o-", color="tab:blue",
                label=f"{'oracle-local' if chooser == 'local' else 'oracle'}:P teachers (P = 0 is uniform)")
        for g, x, y in zip(controls, xs, ys, strict=True):
            seeds = g.get(key + "_per_seed", [])
            ax.scatter([x] * len(seeds), seeds, s=10, color="tab:blue", alpha=0.35)
            if not math.isnan(y):
                ax.annotate(g["label"].replace("MAPPO+", ""), (x, y), textcoords="offset points", xytext=(4, 4),
                            fontsize=7)
        for i, g in enumerate(llm):  # each LLM row its own colour and marker: several may sit close together
            y, colour = g.get(key, math.nan), LLM_COLOURS[i % len(LLM_COLOURS)]
            marker = "*DPXv^"[i // len(LLM_COLOURS) % 6]
            ax.scatter([g["teacher_p_chooser"]], [y], marker=marker, s=180 if marker == "*" else 80, color=colour,
                       zorder=5, edgecolors="black", linewidths=0.4,
                       label=f"{g['label']} (top-1 agreement {g['teacher_top1']:.2f})")
            ax.scatter([g["teacher_p_chooser"]] * len(g.get(key + "_per_seed", [])), g.get(key + "_per_seed", []),
                       marker=marker, s=30, color=colour, alpha=0.4)
        if base is not None and not math.isnan(base.get(key, math.nan)):
            ax.axhline(base[key], color="grey", ls="--", lw=1, label=f"{base['label']} (no teacher)")
        ax.set_xlabel(f"teacher's mean probability on the {'local' if chooser == 'local' else 'scripted'} "
                      f"chooser's option")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
    from matplotlib.ticker import FuncFormatter

    axes[0].yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v / 1e3:g}k"))
    height = 4 + 0.2 * legend_rows
    fig.text(0.5, 1 - 0.05 / height, "small dots: single seeds (a seed that never reached 90 % is not drawn)",
             ha="center", va="top", fontsize=8)
    fig.tight_layout(rect=(0, (0.15 + 0.17 * legend_rows) / height, 1, 1 - 0.25 / height))
    fig.legend(*axes[0].get_legend_handles_labels(), fontsize=7, loc="lower center", ncol=2, frameon=False)
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png"))
    plt.close(fig)


def write_timing(path: Path, command: str, now: dict[str, float], groups: list[dict[str, Any]],
                 datasets: list[Path]) -> None:
    """How long the table took, whatever number of invocations it was run in: the training time
    summed over its runs (from their metrics), the LLM time summed over the transcripts, and each
    invocation's wall time."""
    import duckdb

    history = json.loads(path.read_text()).get("invocations", []) if path.is_file() else []
    history.append({"at": time.strftime("%Y-%m-%d %H:%M:%S"), **{k: round(v, 1) for k, v in now.items()}})
    llm = 0.0
    for d in datasets:
        if any((d / "transcripts").glob("*.parquet")):
            llm += duckdb.sql(f"select sum(latency_s) from '{d}/transcripts/*.parquet'").fetchall()[0][0] or 0.0
    train = sum(sum(v for v in g.get("train_seconds_per_seed", []) if not math.isnan(v)) for g in groups)
    blob = {"command": command, "train_seconds_all_runs": round(train), "llm_seconds_all_labels": round(llm),
            "note": "runs train --jobs at a time, one core each; wall time is about train / jobs + llm",
            "invocations": history}
    path.write_text(json.dumps(blob, indent=2) + "\n")


def settings_differ(cfg: Any) -> str | None:
    """Why the run folder of ``cfg`` cannot be reused for it (it was trained with other settings; its
    budget may grow), or None."""
    from llm4marl.distill.config import TrainConfig

    saved_path = cfg.out / "config.json"
    if not saved_path.is_file():
        return None
    raw = json.loads(saved_path.read_text())  # one from before threads were recorded ran here with 1: not compared
    if cfg.actor == "auto":  # config.json holds what it resolved to
        from llm4marl.distill.actors import default_actor

        cfg = replace(cfg, actor=default_actor(cfg.n_agents))
    if cfg.teacher_temperature is None:  # likewise (it depends on what --avoid-failures finds in the data)
        from llm4marl.distill.train import with_dataset_env, with_teacher_settings

        cfg = with_teacher_settings(with_dataset_env(cfg))[0]
    saved, wanted = TrainConfig.from_json(raw).to_json(), cfg.to_json()
    ignored = {"out", "total_steps", "env_kwargs"} | ({"threads"} if "threads" not in raw else set())
    differ = sorted(k for k in wanted if k not in ignored and saved[k] != wanted[k])
    if not differ:
        return None
    return (f"{cfg.out} was trained with other settings than this table asks for ("
            + ", ".join(f"{k}: {saved[k]!r} there, {wanted[k]!r} here" for k in differ) + ")")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("experiment", type=Path)
    parser.add_argument("--jobs", type=int, default=2, help="runs trained at once (one core each)")
    parser.add_argument("--runs", type=Path, default=None, help="default: runs/<name>")
    parser.add_argument("--results", type=Path, default=None, help="default: docs/results/<name>")
    parser.add_argument("--envs", nargs="+", default=None, help="only these of the file's envs (a partial table)")
    parser.add_argument("--methods", nargs="+", default=None,
                        help="only the [[method]]s with these labels (a partial table; give it its own --results)")
    parser.add_argument("--seeds", nargs="+", type=int, default=None,
                        help="only these of the file's seeds (a partial table; give it its own --results)")
    args = parser.parse_args()
    exp = tomllib.loads(args.experiment.read_text())
    if args.envs:
        unknown = set(args.envs) - set(exp["envs"])
        if unknown:
            parser.error(f"{', '.join(sorted(unknown))} not in {args.experiment}: it has {', '.join(exp['envs'])}")
        exp["envs"] = args.envs
    if args.methods:
        labels = [m["label"] for m in exp.get("method", [])]
        unknown = set(args.methods) - set(labels)
        if unknown:
            parser.error(f"{', '.join(sorted(unknown))} not in {args.experiment}: it has {', '.join(labels)}")
        exp["method"] = [m for m in exp["method"] if m["label"] in args.methods]
    if args.seeds:
        unknown = set(args.seeds) - set(exp["seeds"])
        if unknown:
            parser.error(f"seed(s) {', '.join(map(str, sorted(unknown)))} not in {args.experiment}: it has "
                         f"{', '.join(map(str, exp['seeds']))}")
        exp["seeds"] = args.seeds
    name = exp["name"]
    runs = args.runs or ROOT / "runs" / exp.get("runs", name)  # experiments may share runs (quality, marl)
    results = args.results or ROOT / "docs" / "results" / name
    started = time.perf_counter()
    timing: dict[str, float] = {}

    t = time.perf_counter()
    data = {env: make_data(exp, env, runs) for env in exp["envs"]}
    timing["collect_and_label_s"] = time.perf_counter() - t

    jobs = []
    for env in exp["envs"]:
        path, teacher_id = data[env]
        for m in exp.get("method", []):
            settings = {**stage(exp, env, "train"), **{k: v for k, v in m.items() if k != "label"}}
            uses_labels = settings.get("teacher") == "labels" or (settings.get("teacher") is None and
                                                                   settings.get("teacher_coef", 1.0) > 0)
            # its exploratory episodes (avoid_failures), or its situations (teach_only)
            reads_data = uses_labels or settings.get("avoid_failures", False) or "teach_only" in settings
            reads_labels = uses_labels or settings.get("teach_only") == "labelled"
            for seed in exp["seeds"]:
                cfg = {"env": env, "out": str(runs / env / f"{slug(m['label'])}-s{seed}"), "seed": seed, "threads": 1,
                       "label": m["label"], "labels": str(path) if reads_data else None,
                       "teacher_id": teacher_id if reads_labels else None, **settings}
                if not reads_labels:
                    cfg.pop("teacher_id")
                jobs.append(("train", cfg))
        for entry in exp.get("alone", []):
            jobs.append(("alone", (env, entry, str(path), teacher_id, str(runs / env / slug(entry["label"])))))

    stale = [why for kind, job in jobs if kind == "train" for why in [settings_differ(run_config(job))] if why]
    if stale:
        raise SystemExit("\n".join(stale) + "\nmove those runs away, or give the table its own --runs.")

    t = time.perf_counter()
    episodes = exp.get("eval_episodes", 100)
    train_seconds = 0.0
    with ProcessPoolExecutor(args.jobs, mp_context=get_context("spawn")) as pool:
        futures = [pool.submit(train_and_eval, job, episodes) if kind == "train" else
                   pool.submit(alone_eval, *job, episodes) for kind, job in jobs]
        for i, future in enumerate(as_completed(futures), 1):
            out, trained, evaluated = future.result()
            train_seconds += trained
            print(f"[{i}/{len(futures)}] {Path(out).relative_to(runs)}: trained {trained:.0f}s, "
                  f"evaluated {evaluated:.0f}s", flush=True)
    timing["train_and_eval_wall_s"] = time.perf_counter() - t
    timing["train_cpu_s"] = train_seconds

    from llm4marl.distill.report import report

    extra: dict[tuple[str, str], dict[str, Any]] = {}
    for env in exp["envs"]:
        path, teacher_id = data[env]
        for label, figures in agreements(exp, env, path, teacher_id).items():
            from llm4marl.envs import resolve

            extra[(resolve(env).id, label)] = figures
    paths = [Path(cfg["out"]) if kind == "train" else Path(job[4]) for kind, job in jobs for cfg in [job]]
    columns = [("teacher top-1 agreement", "teacher_top1"), ("teacher P(chooser's option)", "teacher_p_chooser")]
    rep = report(paths, results, exp.get("title", name), extra, columns)
    if "quality" in exp:
        for env in dict.fromkeys(g["env"] for g in rep.groups):
            quality_plot([g for g in rep.groups if g["env"] == env], results / f"quality-{env}.png",
                         exp["quality"].get("chooser", "full"))
    timing["total_s"] = time.perf_counter() - started
    write_timing(results / "timing.json", f"python experiments/run.py {args.experiment} --jobs {args.jobs}", timing,
                 rep.groups, [data[env][0] for env in exp["envs"]])
    print(rep.markdown)
    print(f"timing: {json.dumps(timing)}\nwrote {results}")


if __name__ == "__main__":
    sys.exit(main())
