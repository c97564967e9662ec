"""Benchmark: templates compared where the student meets them -- per agent-step on fresh exploratory data.

For each env, one fresh dataset is collected (the ``skills`` policy, a seed no template was written
on) and copied once per template; each copy is labelled with its template (score mode, one round,
the embedded model unless ``--model``), the envs taken in turn and the templates alternated within
each, so machine noise falls on every template alike. Per template it prints:

- top-1 agreement with the scripted chooser and the mean P of the chooser's option, per agent-step
  (``llm4marl.pipeline.quality.step_agreement``: each row of the data its own target), over the rows
  of the labelled contexts -- all of them, or the ``--limit`` most visited of each env;
- the same against the local chooser (``--teacher oracle-local``'s: each agent decides on its own
  memory; ``llm4marl.pipeline.quality.local_targets``), on the envs that have one (not
  BlockedUnlockPickup), and the mean P at ``--temperatures`` (what ``train --teacher-temperature``
  makes of the same labels; top-1 does not move);
- their means over the envs and over the multi-agent ones (RedBlueDoors, LockedHallway,
  BlockedUnlockPickup; against the local chooser, those of them that have one);
- seconds per LLM call and its ratio to the first template's (issue 14's cost bar: <= 1.5).

Resumable: a dataset already collected is reused, a label run already done is not redone (so a
rerun's seconds are those of what it labelled then; delete ``--out`` to time afresh).

    python benchmarks/fresh_agreement.py --out runs/fresh --seed 7000 --episodes 20 --limit 150 \\
        --prompts kshot benchmarks/prompts/kshot-wait.txt
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from llm4marl.datasets.store import Dataset
from llm4marl.distill.teacher import sharpen
from llm4marl.errors import UserError
from llm4marl.pipeline.collect import CollectConfig, collect
from llm4marl.pipeline.label import LabelConfig, label, teacher_distributions
from llm4marl.pipeline.quality import local_targets, step_agreement

ENVS = ("SimpleDoorKey", "LavaDoorKey", "RedBlueDoors-6x6", "LockedHallway-2Rooms", "BlockedUnlockPickup")
MULTI = ("RedBlueDoors-6x6", "LockedHallway-2Rooms", "BlockedUnlockPickup")


def slug(prompt: str) -> str:
    return Path(prompt).stem if prompt.endswith(".txt") else prompt


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--envs", nargs="+", default=list(ENVS))
    parser.add_argument("--prompts", nargs="+", default=["kshot", "benchmarks/prompts/kshot-wait.txt"])
    parser.add_argument("--seed", type=int, default=7000)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--limit", type=int, default=None, help="label the most visited contexts of each env only")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--model", type=Path, default=None)
    parser.add_argument("--temperatures", nargs="+", type=float, default=[0.5, 0.25])
    args = parser.parse_args()

    results: dict[str, dict[str, dict[str, float]]] = {slug(p): {} for p in args.prompts}
    for env in args.envs:
        base = args.out / "data" / env
        if not (base / "manifest.json").exists():
            collect(CollectConfig(env=env, out=base, episodes=args.episodes, policy="skills", seed=args.seed))
        for prompt in args.prompts:
            copy = args.out / slug(prompt) / env
            if not copy.exists():
                shutil.copytree(base, copy)
            done = label(LabelConfig(data=copy, prompt=prompt, rounds=1, threads=args.threads, limit=args.limit,
                                     model=args.model))
            ds = Dataset.open(copy)
            row = measure(ds, done.teacher_id, args.temperatures)
            row.update(llm_calls=done.llm_calls, seconds=done.seconds)
            results[slug(prompt)][env] = row
            local = (f"local: top-1 {row['local_top1']:.3f}  P {row['local_mean_p']:.3f}  " if "local_top1" in row
                     else "")
            print(f"{env:<22} {slug(prompt):<14} top-1 {row['top1']:.3f}  P {row['mean_p']:.3f}  {local}"
                  f"over {row['agent_steps']:,} agent-steps  {done.llm_calls} calls in {done.seconds:.0f} s",
                  flush=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=2))

    first = slug(args.prompts[0])
    cost0 = _per_call(results[first])
    print(f"\nper agent-step against the chooser, fresh data (seed {args.seed}, {args.episodes} episodes per env, "
          f"{'all contexts' if args.limit is None else f'the {args.limit} most visited contexts per env'})")
    print(f"{'template':<16}{'top-1 (envs)':>14}{'P (envs)':>10}{'top-1 (multi)':>15}"
          f"{'local: top-1 (multi)':>22}{'P (multi)':>11}{'s / call':>10}{'cost':>7}")
    for name, per_env in results.items():
        envs = list(per_env)
        multi = [e for e in envs if e in MULTI]
        local = [e for e in multi if "local_top1" in per_env[e]]
        cost = _per_call(per_env)
        print(f"{name:<16}{_mean(per_env, 'top1', envs):>14.3f}{_mean(per_env, 'mean_p', envs):>10.3f}"
              f"{_mean(per_env, 'top1', multi):>15.3f}{_mean(per_env, 'local_top1', local):>22.3f}"
              f"{_mean(per_env, 'local_mean_p', local):>11.3f}{cost:>10.2f}{cost / cost0:>6.2f}x")
    for t in args.temperatures:
        print(f"mean P at T = {t}: " + ", ".join(
            f"{name} {_mean(per_env, f'mean_p_t{t}', list(per_env)):.3f} (local, multi: "
            f"{_mean(per_env, f'local_mean_p_t{t}', [e for e in per_env if f'local_mean_p_t{t}' in per_env[e]]):.3f})"
            for name, per_env in results.items()))


def measure(ds: Dataset, teacher_id: str, temperatures: list[float]) -> dict[str, float]:
    """Per agent-step agreement of ``teacher_id``'s labels with the full-state chooser and, where the
    env family has one, the local chooser; mean P also at each of ``temperatures``."""
    labels = teacher_distributions(ds, teacher_id)
    try:
        local = local_targets(ds)
    except UserError:  # no local chooser for this family
        local = None
    a = step_agreement(labels, ds)
    row = {"top1": a.top1, "mean_p": a.mean_p, "agent_steps": a.n}
    if local is not None:
        b = step_agreement(labels, ds, local)
        row.update(local_top1=b.top1, local_mean_p=b.mean_p)
    for t in temperatures:
        sharp = {k: (o, sharpen(p, t)) for k, (o, p) in labels.items()}
        row[f"mean_p_t{t}"] = step_agreement(sharp, ds).mean_p
        if local is not None:
            row[f"local_mean_p_t{t}"] = step_agreement(sharp, ds, local).mean_p
    return row


def _mean(per_env: dict[str, dict[str, float]], key: str, envs: list[str]) -> float:
    return sum(per_env[e][key] for e in envs) / len(envs) if envs else float("nan")


def _per_call(per_env: dict[str, dict[str, float]]) -> float:
    calls = sum(r["llm_calls"] for r in per_env.values())
    return sum(r["seconds"] for r in per_env.values()) / calls if calls else float("nan")


if __name__ == "__main__":
    main()
