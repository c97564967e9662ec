"""Benchmark: would a sentence saying that a held key's door is not found yet make the model explore?

The default teacher's one error on Table 1's envs (docs/results.md, "Table 1's envs: what the LLM's one
error costs"): an agent that holds a key and has not seen that key's door is told to drop the key, where
the chooser explores. A text version that adds one sentence to just those texts would leave every other
text, and so every other label, as it is. This measures that before building it: the key-holder texts
without their door of a fresh exploratory dataset are scored round 1 as they are and with each sentence
appended, and it prints per template and sentence the top options' verbs, the top-1 agreement with the
chooser and the mean P of "explore".

    python benchmarks/key_sentence.py [--envs SimpleDoorKey LavaDoorKey LockedHallway-2Rooms] [--seed 1000]
        [--episodes 60] [--prompts kshot kshot-open-last-lava kshot-lockedhallway]
"""

from __future__ import annotations

import argparse
import re
import tempfile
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

HOLDS = re.compile(r"holds an? (\w+) key")
#: appended to the text ("" = the text as it is); {c} is the held key's colour
SENTENCES = ("", " It has not seen the {c} door.", " It has not found the {c} door yet.",
             " The {c} door is not in sight.")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=["SimpleDoorKey", "LavaDoorKey", "LockedHallway-2Rooms"])
    parser.add_argument("--seed", type=int, default=1000, help="collect seed (fresh situations)")
    parser.add_argument("--episodes", type=int, default=60)
    parser.add_argument("--pairs", type=int, default=25, help="key-holder agent texts per env at most")
    parser.add_argument("--prompts", nargs="+", default=["kshot", "kshot-open-last-lava", "kshot-lockedhallway"])
    parser.add_argument("--model", type=Path, default=None)
    args = parser.parse_args()

    backend = LlamaCppBackend(args.model, n_threads=1)
    for env in args.envs:
        out = Path(tempfile.mkdtemp()) / env
        collect(CollectConfig(env=env, out=out, episodes=args.episodes, policy="skills", seed=args.seed))
        dataset = Dataset.open(out)
        targets = oracle_targets(dataset)
        pairs, seen = [], set()  # (cid, agent, text, options, colour), one per distinct agent text
        for cid, (texts, options) in distinct_contexts(dataset).items():
            for agent, text in enumerate(texts):
                held = HOLDS.search(text)
                if held and f"{held.group(1)} door" not in text and text not in seen:
                    seen.add(text)
                    pairs.append((cid, agent, text, options[agent], held.group(1)))
        pairs = pairs[: args.pairs]
        chooser = Counter(targets[(cid, agent)].option.split()[0] for cid, agent, *_ in pairs)
        print(f"{env}, seed {args.seed}: {len(pairs)} key-holder texts without their door; "
              f"the chooser: {dict(chooser)}")
        if not pairs:
            continue
        task = task_for(resolve(env).family, dataset.manifest["env"]["kwargs"])
        for name in args.prompts:
            template = load_template(name)
            teacher = Teacher(backend, template, make_spec(LabelConfig(data=out, rounds=1), template, backend.name,
                                                           backend.sha256), task)
            for sentence in SENTENCES:
                verbs: Counter[str] = Counter()
                agree, p_explore = 0, 0.0
                for cid, agent, text, options, colour in pairs:
                    asked = text + sentence.format(c=colour)
                    probs = teacher.answer(Ask(f"{cid}{sentence}", agent, 1, asked, tuple(options), "")).probs
                    best = options[max(range(len(options)), key=lambda i: (probs[i], -i))]
                    verbs[best.split()[0]] += 1
                    agree += best == targets[(cid, agent)].option
                    p_explore += probs[options.index("explore")] if "explore" in options else 0.0
                print(f"  {template.name:<24} {sentence.format(c='<colour>') or '(as it is)':<40} top {dict(verbs)}  "
                      f"agree {agree}/{len(pairs)}  mean P(explore) {p_explore / len(pairs):.2f}", flush=True)


if __name__ == "__main__":
    main()
