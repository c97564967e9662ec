"""Benchmark: what does a template tell an agent that holds a key and knows that key's door is locked
(``--case locked``, the default) -- or knows that door open already (``--case open``)?

The LLM's failure on LockedHallway-4Rooms (docs/results.md, "the LLM with a refresh's reach"): where the
agent holds a key and its text names that key's door locked, the chooser opens the door; the default
kshot template says "drop the key" in most such labels. This labels those agent texts, and only those,
with each template (round 1, no debate) and reports, per template, the share whose top option opens
the agent's door / drops its key / explores / is something else, the mean probability of opening the
door and of dropping the key, and the top-1 agreement with the scripted chooser on the same pairs.
With ``--case open`` the key has done its work: the chooser drops it (to free the hands for the next
key), and a greedy student that does not is what fails LockedHallway-4Rooms' greedy eval (docs/results.md,
2026-12-25).

    python benchmarks/keyholders.py [--env LockedHallway-4Rooms] [--seed 3000] [--episodes 100]
        [--situations 60] [--prompts kshot kshot-open-last ...] [--case locked|open]
        [--out keyholders.json]

The situations come from a fresh exploratory dataset (skills policy, ``--seed``), the most visited first,
an agent text kept once (the same text is the same prompt). Each pair is scored with its own agent's
prompt; the other agents of the joint situation are not labelled (round 1 does not read them).
"""

from __future__ import annotations

import argparse
import json
import re
import tempfile
import time
from collections import Counter
from pathlib import Path

from llm4marl.datasets.store import Dataset
from llm4marl.envs import resolve
from llm4marl.pipeline.backends import LlamaCppBackend
from llm4marl.pipeline.collect import CollectConfig, collect
from llm4marl.pipeline.label import LabelConfig, distinct_contexts, make_spec
from llm4marl.pipeline.prompt import load_template, task_for
from llm4marl.pipeline.quality import oracle_targets
from llm4marl.pipeline.teacher import Ask, Teacher

PROMPTS = Path(__file__).parent / "prompts"
DEFAULT_PROMPTS = ("kshot", "kshot-open-last", str(PROMPTS / "kshot-wait.txt"),
                   "kshot-lockedhallway")
HOLDS = re.compile(r"holds an? (\w+) key")


def key_holder(text: str, door: str = "locked") -> str | None:
    """The colour of the key the agent holds when its text also names that colour's door ``door``
    (locked, or open)."""
    held = HOLDS.search(text)
    if held and re.search(rf"\b{door} {held.group(1)} door", text):
        return held.group(1)
    return None


def kind(option: str, colour: str) -> str:
    if option == f"open {colour} door":
        return "open its door"
    if option == f"drop {colour} key":
        return "drop its key"
    return option.split()[0] if option.split()[0] in ("explore", "wait") else "other"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="LockedHallway-4Rooms")
    parser.add_argument("--seed", type=int, default=3000, help="collect seed (fresh situations)")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--situations", type=int, default=60, help="key-holder agent texts to label")
    parser.add_argument("--prompts", nargs="*", default=list(DEFAULT_PROMPTS), help="templates (names or files)")
    parser.add_argument("--model", type=Path, default=None)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--case", choices=("locked", "open"), default="locked",
                        help="the held key's door as the agent's text names it")
    parser.add_argument("--out", type=Path, default=None, help="write the results as JSON")
    args = parser.parse_args()

    out = Path(tempfile.mkdtemp()) / args.env
    collect(CollectConfig(env=args.env, out=out, episodes=args.episodes, policy="skills", seed=args.seed))
    dataset = Dataset.open(out)
    targets = oracle_targets(dataset)
    pairs, seen = [], set()  # (cid, agent, text, options, colour), one per distinct agent text
    for cid, (texts, options) in distinct_contexts(dataset).items():
        for agent, text in enumerate(texts):
            colour = key_holder(text, args.case)
            its_option = f"open {colour} door" if args.case == "locked" else f"drop {colour} key"
            if colour and text not in seen and its_option in options[agent]:
                seen.add(text)
                pairs.append((cid, agent, text, options[agent], colour))
    pairs = pairs[: args.situations]
    chooser = Counter(kind(targets[(cid, a)].option, colour) for cid, a, _t, _o, colour in pairs)
    print(f"{args.env}, seed {args.seed}: {len(seen)} key-holder agent texts (its door {args.case}), "
          f"{len(pairs)} labelled; "
          f"the chooser's choice there: {dict(chooser)}")

    backend = LlamaCppBackend(args.model, n_threads=args.threads)
    task = task_for(resolve(args.env).family, dataset.manifest["env"]["kwargs"])
    results = {"env": args.env, "seed": args.seed, "case": args.case, "pairs": len(pairs), "chooser": dict(chooser),
               "model": backend.name, "prompts": {}}
    for name in args.prompts:
        template = load_template(name)
        spec = make_spec(LabelConfig(data=out, rounds=1), template, backend.name, backend.sha256)
        teacher = Teacher(backend, template, spec, task)
        started = time.perf_counter()
        kinds: Counter[str] = Counter()
        p_open = p_drop = agree = 0.0
        rows = []
        for cid, agent, text, options, colour in pairs:
            probs = teacher.answer(Ask(cid, agent, 1, text, tuple(options), "")).probs
            best = options[max(range(len(options)), key=lambda i: (probs[i], -i))]
            kinds[kind(best, colour)] += 1
            opens = f"open {colour} door"
            p = probs[options.index(opens)] if opens in options else 0.0
            p_open += p
            drop = f"drop {colour} key"
            p_drop += probs[options.index(drop)] if drop in options else 0.0
            agree += best == targets[(cid, agent)].option
            rows.append({"text": text, "choice": best, "p_open": p, "chooser": targets[(cid, agent)].option})
        n = max(1, len(pairs))
        row = {"choices": dict(kinds), "mean_p_open": p_open / n, "mean_p_drop": p_drop / n, "top1": agree / n,
               "seconds": time.perf_counter() - started, "pairs": rows}
        results["prompts"][template.name] = row
        print(f"{template.name:<24} open {kinds['open its door']:>3}  drop {kinds['drop its key']:>3}  "
              f"explore {kinds['explore']:>3}  other {kinds['other'] + kinds['wait']:>3}   "
              f"mean P(open) {row['mean_p_open']:.3f}  P(drop) {row['mean_p_drop']:.3f}   "
              f"top-1 vs chooser {row['top1']:.3f}   "
              f"({row['seconds']:.0f}s)", flush=True)
        if args.out:
            args.out.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
