"""Benchmark: how good a teacher is the LLM? Agreement with the scripted chooser, per prompt style
and per debate round, beside the always-explore and uniform baselines.

Collects fresh exploratory datasets (skills policy, seeds the prompts have never seen), takes up to
``--contexts`` distinct joint situations per env, drops any agent text that appears verbatim in a
measured template's worked examples, labels them with every style, and reports top-1 agreement with the
chooser's most frequent option and the mean probability given to it (see llm4marl.pipeline.quality).

    python benchmarks/teacher_quality.py [--contexts 12] [--model PATH] [--text 2] [--out results.json]

Each style's round-1 mean P is also reported at ``--temperatures`` (what ``train --teacher-temperature``
makes of the same labels; top-1 does not move), and its round-1 distributions are kept in the JSON.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from llm4marl.datasets.store import Dataset
from llm4marl.distill.teacher import sharpen
from llm4marl.envs import resolve
from llm4marl.pipeline.backends import LlamaCppBackend
from llm4marl.pipeline.collect import CollectConfig, collect
from llm4marl.pipeline.label import LabelConfig, distinct_contexts, make_spec
from llm4marl.pipeline.prompt import AUTO, BUILTIN, load_template, task_for, template_for
from llm4marl.pipeline.quality import agreement, baselines, oracle_targets
from llm4marl.pipeline.teacher import Teacher, aggregate

PROMPTS = Path(__file__).parent / "prompts"  # templates measured here, not built in
ENVS = ("RedBlueDoors-6x6", "LockedHallway-2Rooms", "BlockedUnlockPickup", "SimpleDoorKey", "LavaDoorKey")
#: (label, template, length_norm, order_average, other LabelConfig settings)
STYLES: tuple[tuple[str, str, bool, int, dict], ...] = (
    ("zero-shot", "zeroshot", False, 1, {}),
    ("zero-shot, length-normalised", "zeroshot", True, 1, {}),
    ("paper's CoT (Fig. 2)", "cot", False, 1, {}),
    ("4-shot examples", "kshot", False, 1, {}),
    ("4-shot examples, length-normalised", "kshot", True, 1, {}),
    ("the default: --prompt auto (the template measured best per env), length-normalised", "auto", True, 1, {}),
    ("the default, debate on conflicts only (--debate conflicts), length-normalised", "auto", True, 1,
     {"debate": "conflicts"}),
    ("4-shot, length-normalised, debate on conflicts only", "kshot", True, 1, {"debate": "conflicts"}),
    ("4-shot, length-normalised, calibrated on N/A", "kshot", True, 1, {"calibrate": "na"}),
    ("4-shot, length-normalised, calibrated on the premise", "kshot", True, 1, {"calibrate": "premise"}),
    ("4-shot, length-normalised, options side by side", "kshot", True, 1, {"batch_options": True}),
    ("4-shot, length-normalised, debate as plans", "kshot", True, 1, {"debate": "plans"}),
    ("4-shot, length-normalised, debate as distributions", "kshot", True, 1, {"debate": "distribution"}),
    ("4-shot + debate examples (plans), length-normalised, debate as plans", str(PROMPTS / "kshot-debate-plans.txt"),
     True, 1, {"debate": "plans"}),
    ("4-shot + debate examples (performs), length-normalised", str(PROMPTS / "kshot-debate-performs.txt"), True, 1, {}),
    ("4-shot text-v2 examples, length-normalised", str(PROMPTS / "kshot-v2.txt"), True, 1, {}),
    ("4-shot + a wait example (text-v2 examples without nearest facts), length-normalised",
     str(PROMPTS / "kshot-wait.txt"), True, 1, {}),
    ("12-shot examples (kshot's four + eight written from the tasks), length-normalised",
     str(PROMPTS / "kshot-12.txt"), True, 1, {}),
    ("4-shot examples, the open-door example last, length-normalised", "kshot-open-last", True, 1,
     {}),
    ("4-shot examples, drop first, a key-holder seeing lava explores, the open-door example last, length-normalised",
     "kshot-open-last-lava", True, 1, {}),
    ("4-shot text-v2 RedBlueDoors examples, length-normalised", str(PROMPTS / "kshot-v2-redbluedoors.txt"), True, 1,
     {}),
    ("8-shot BlockedUnlockPickup examples (written from its task), length-normalised",
     "kshot-blockedunlockpickup", True, 1, {}),
    ("4-shot, noisy channel (the observation scored after each option)", str(PROMPTS / "kshot-channel.txt"), False,
     1, {}),
    ("4 hand-written LockedHallway examples (built in), length-normalised", "kshot-lockedhallway", True, 1, {}),
    ("8 hand-written LockedHallway examples as long as the env's, length-normalised",
     str(PROMPTS / "kshot-lockedhallway-8.txt"), True, 1, {}),
    ("the same 8 reordered (opening last) and recoloured (no colour answers twice), length-normalised",
     "kshot-lockedhallway-8b", True, 1, {}),
    ("12 LockedHallway examples: the built-in four, then the 8 reordered, length-normalised",
     str(PROMPTS / "kshot-lockedhallway-12.txt"), True, 1, {}),
    ("12 LockedHallway examples: the 8 reordered, then the built-in four, length-normalised",
     str(PROMPTS / "kshot-lockedhallway-12r.txt"), True, 1, {}),
    ("options listed", "options", False, 1, {}),
    ("options listed, averaged over 3 orders", "options", False, 3, {}),
)


def example_texts(extra: list[str]) -> set[str]:
    """Observations written into the worked examples of the built-in templates and of ``extra`` (never
    evaluated)."""
    out = set()
    for name in (*BUILTIN, *extra):
        for line in load_template(name).body.splitlines():
            if line.startswith("Observation: You are agent"):
                out.add(line.removeprefix("Observation: ").split(" What should")[0])
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--contexts", type=int, default=12, help="joint situations per env")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--seed", type=int, default=1000, help="collect seed (another seed: fresh situations)")
    parser.add_argument("--model", type=Path, default=None)
    parser.add_argument("--threads", type=int, default=None, help="llama.cpp threads (default: all cores)")
    parser.add_argument("--text", type=int, default=1, help="text version of the collected situations (1 or 2)")
    parser.add_argument("--envs", nargs="*", default=list(ENVS), help="envs to measure on (default: all five)")
    parser.add_argument("--styles", nargs="*", default=None, help="labels of STYLES to run (default: all)")
    parser.add_argument("--temperatures", type=float, nargs="*", default=[0.5, 0.25],
                        help="also report mean P of round 1 sharpened to these teacher temperatures")
    parser.add_argument("--out", type=Path, default=None, help="write the results as JSON")
    args = parser.parse_args()

    backend = LlamaCppBackend(args.model, n_threads=args.threads)
    run = [style for style in STYLES if not args.styles or style[0] in args.styles]
    # every measured template's examples, not only those run: which situations are measured must not
    # depend on --styles, so runs of different styles compare on the same pairs
    examples = example_texts([template for _, template, *_ in STYLES if template not in (*BUILTIN, AUTO)])
    work = []  # (env, dataset, task, [(cid, texts, options)])
    tmp = Path(tempfile.mkdtemp())
    for env in args.envs:
        out = tmp / env
        collect(CollectConfig(env=env, out=out, episodes=args.episodes, policy="skills", seed=args.seed,
                              text=args.text))
        dataset = Dataset.open(out)
        contexts = distinct_contexts(dataset)
        ids = sorted(cid for cid, (texts, _) in contexts.items() if not set(texts) & examples)
        step = max(1, len(ids) // args.contexts)
        chosen = ids[::step][: args.contexts]
        task = task_for(resolve(env).family, dataset.manifest["env"]["kwargs"])
        work.append((env, dataset, task, [(cid, *contexts[cid]) for cid in chosen]))
    targets, options = {}, {}
    for _, dataset, _, items in work:
        targets.update(oracle_targets(dataset))
        for cid, _texts, opts in items:
            for a, o in enumerate(opts):
                options[(cid, a)] = o
    keys = sorted(options)
    print(f"{len(keys)} (context, agent) pairs from {sum(len(w[3]) for w in work)} joint situations over "
          f"{len(args.envs)} envs; model {backend.name}")

    results: dict[str, dict] = {"baselines": {k: vars(v) for k, v in baselines(options, targets, keys).items()},
                                "styles": {}, "pairs": len(keys), "model": backend.name, "text": args.text}
    for name, v in results["baselines"].items():
        print(f"{name:<44} top-1 {v['top1']:.3f}   mean P(oracle) {v['mean_p']:.3f}")
    for label, template_name, length_norm, order_average, other in run:
        started = time.perf_counter()
        per_round: dict[int, dict] = {1: {}, 2: {}}
        per_env: dict[int, dict[str, dict]] = {1: {}, 2: {}}
        for env, dataset, task, items in work:
            spec_env = resolve(env)
            template = load_template(template_for(template_name, spec_env.id, dataset.manifest["env"]["kwargs"],
                                                  spec_env.defaults))
            config = LabelConfig(data=tmp, rounds=2, length_norm=length_norm, order_average=order_average, **other)
            spec = make_spec(config, template, backend.name, backend.sha256)
            teacher = Teacher(backend, template, spec, task)
            for cid, texts, opts in items:
                result = teacher.label(cid, texts, opts)
                for lab in result.labels:
                    per_round[lab.round][(cid, lab.agent)] = (lab.options, lab.probs)
                    per_env[lab.round].setdefault(env, {})[(cid, lab.agent)] = (lab.options, lab.probs)
        mean = {k: (per_round[1][k][0], aggregate([per_round[1][k][1], per_round[2][k][1]], "mean"))
                for k in per_round[1]}
        row = {"round 1": vars(agreement(per_round[1], targets)), "round 2": vars(agreement(per_round[2], targets)),
               "mean of rounds": vars(agreement(mean, targets)),
               **{f"per env (round {r})": {env: vars(agreement(d, targets)) for env, d in per_env[r].items()}
                  for r in (1, 2)},
               "seconds": time.perf_counter() - started}
        # train --teacher-temperature T on these labels: top-1 unchanged, mean P moves
        row["round 1 at temperature"] = {
            str(t): vars(agreement({k: (o, sharpen(p, t)) for k, (o, p) in per_round[1].items()}, targets))
            for t in args.temperatures}
        row["pairs (round 1)"] = [[cid, a, list(o), list(p)] for (cid, a), (o, p) in sorted(per_round[1].items())]
        results["styles"][label] = row
        print(f"{label:<44} top-1 {row['round 1']['top1']:.3f} / {row['round 2']['top1']:.3f} / "
              f"{row['mean of rounds']['top1']:.3f}   mean P(oracle) {row['round 1']['mean_p']:.3f} / "
              f"{row['round 2']['mean_p']:.3f} / {row['mean of rounds']['mean_p']:.3f}   ({row['seconds']:.0f}s)",
              flush=True)
        print(" " * 44 + " mean P(oracle), round 1, at temperature " + ", ".join(
            f"{t}: {v['mean_p']:.3f}" for t, v in row["round 1 at temperature"].items()), flush=True)
        if args.out:
            args.out.write_text(json.dumps(results, indent=2))
    best = max(results["styles"].items(), key=lambda kv: (kv[1]["round 1"]["top1"], kv[1]["round 1"]["mean_p"]))
    print(f"\nbest style by round-1 top-1 agreement: {best[0]}")
    print("columns: round 1 / round 2 (debate) / mean of the two rounds (voting)")


if __name__ == "__main__":
    main()
