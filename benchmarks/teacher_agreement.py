"""How close is a labelled dataset's teacher to each scripted chooser? No LLM call: the labels are read.

    python benchmarks/teacher_agreement.py docs/results/datasets/marl/* [--json out.json]

Per dataset and debate aggregate (round 1 alone, the last round): top-1 agreement and the mean
probability given to the target, over the labelled (context, agent) pairs, against the full-state
chooser (its most frequent option there, ``oracle_targets``) and the local chooser (``local_targets``,
found by replaying the dataset's episodes), with uniform over the admissible options beside them, the
full-state chooser's text-only ceiling, and how often the two choosers pick the same option.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from llm4marl.datasets.store import Dataset
from llm4marl.pipeline.label import teacher_distributions
from llm4marl.pipeline.quality import agreement, baselines, local_targets, oracle_targets


def measure(path: Path, teacher_id: str | None) -> dict:
    ds = Dataset.open(path)
    full, local = oracle_targets(ds), local_targets(ds)
    out = {"dataset": str(path), "env": ds.manifest["env"]["id"]}
    for how in ("first", "last"):
        labels = teacher_distributions(ds, teacher_id, how)
        keys = [k for k in labels if k in full and k in local]
        options = {k: labels[k][0] for k in keys}
        base = baselines(options, full, keys)
        a_full, a_local = agreement(labels, full, keys), agreement(labels, local, keys)
        out[how] = {"pairs": len(keys), "full_top1": a_full.top1, "full_mean_p": a_full.mean_p,
                    "local_top1": a_local.top1, "local_mean_p": a_local.mean_p,
                    "uniform_top1_full": base["uniform"].top1,
                    "uniform_top1_local": sum(1.0 / len(options[k]) for k in keys) / len(keys),
                    "full_text_ceiling": base["text-only ceiling"].top1,
                    "choosers_agree": sum(full[k].option == local[k].option for k in keys) / len(keys)}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("datasets", nargs="+", type=Path)
    parser.add_argument("--teacher-id", default=None)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    rows = [measure(p, args.teacher_id) for p in args.datasets]
    print(f"{'env':<26}{'rounds':>7}{'pairs':>6}  {'full: top-1 / P':>16}  {'local: top-1 / P':>17}"
          f"{'uniform':>9}{'ceiling':>9}{'same':>6}")
    for r in rows:
        for how in ("first", "last"):
            m = r[how]
            print(f"{r['env']:<26}{'1' if how == 'first' else 'last':>7}{m['pairs']:>6}  "
                  f"{m['full_top1']:>8.3f} / {m['full_mean_p']:.3f}  {m['local_top1']:>9.3f} / {m['local_mean_p']:.3f}"
                  f"{m['uniform_top1_full']:>9.3f}{m['full_text_ceiling']:>9.3f}{m['choosers_agree']:>6.2f}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
