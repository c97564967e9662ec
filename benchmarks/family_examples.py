"""Prototype (issue 14, part 4): k-shot examples drawn from the env family at hand, without the
chooser's labels -- the family's own situations (collect seed 3000: neither the development seeds
1000 nor the held-out 2000) answered by the model itself with the default template, its most
confident answers kept, one per option (at most 4). Compared on teacher_quality.py's development
situations (round 1, 12 per env) with the default template: "family 4" replaces the four fixed
examples with these, "generic 4 + family 4" adds them after the fixed ones.

"hand-written 4" and "generic 4 + hand-written 4" do the same with four examples per family written
by hand from the task sentence alone (prior knowledge, like the task sentence itself: what a user
who knows the task would write; not the chooser's answers). Situations whose text is an example's
are left out of the evaluation.

    python benchmarks/family_examples.py [--variants default "hand-written 4"] [--seed 2000] [--out results.json]
"""
import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from teacher_quality import ENVS, example_texts

from llm4marl.datasets.store import Dataset
from llm4marl.envs import resolve
from llm4marl.pipeline.backends import LlamaCppBackend
from llm4marl.pipeline.collect import CollectConfig, collect
from llm4marl.pipeline.label import LabelConfig, distinct_contexts, make_spec
from llm4marl.pipeline.prompt import load_template, parse_template, task_for
from llm4marl.pipeline.quality import agreement, oracle_targets
from llm4marl.pipeline.teacher import Teacher

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--out", type=Path, default=None, help="write the results as JSON")
parser.add_argument("--seed", type=int, default=1000, help="collect seed of the evaluated situations (2000: held out)")
parser.add_argument("--variants", nargs="+", default=None, help="which variants (default: all)")
parser.add_argument("--envs", nargs="+", default=list(ENVS))
args = parser.parse_args()

#: Four examples per env family, written from the task sentence (llm4marl.pipeline.prompt.TASKS) alone.
HAND = {
    "redbluedoors": [
        ("You are agent 1. Agent 1 sees a closed red door and a closed blue door, and holds nothing.", "open red door"),
        ("You are agent 2. Agent 2 sees an open red door and a closed blue door, and holds nothing.", "open blue door"),
        ("You are agent 1. Agent 1 sees a closed blue door, and holds nothing.", "explore"),
        ("You are agent 2. Agent 2 sees agent 1, and holds nothing.", "explore")],
    "lockedhallway": [
        ("You are agent 1. Agent 1 sees a red key, a locked red door and a locked blue door, and holds nothing.",
         "pick up red key"),
        ("You are agent 2. Agent 2 sees a locked blue door and an open red door, and holds a blue key.",
         "open blue door"),
        ("You are agent 1. Agent 1 sees a locked green door and an open purple door, and holds a purple key.",
         "drop purple key"),
        ("You are agent 2. Agent 2 sees a locked grey door and agent 1 holding a grey key, and holds nothing.",
         "wait")],
    "blockedunlockpickup": [
        ("You are agent 1. Agent 1 sees a green key, a yellow ball and a locked green door, and holds nothing.",
         "pick up yellow ball"),
        ("You are agent 2. Agent 2 sees a locked green door, and holds a yellow ball.", "drop yellow ball"),
        ("You are agent 1. Agent 1 sees a green key and a locked green door, and holds nothing.", "pick up green key"),
        ("You are agent 2. Agent 2 sees a purple box and an open red door, and holds a red key.", "drop red key")],
    "doorkey": [
        ("You are agent 1. Agent 1 sees a blue key and a locked blue door, and holds nothing.", "pick up blue key"),
        ("You are agent 1. Agent 1 sees a locked grey door, and holds a grey key.", "open grey door"),
        ("You are agent 1. Agent 1 sees nothing, and holds nothing.", "explore"),
        ("You are agent 1. Agent 1 sees a locked red door, and holds nothing.", "explore")],
}
backend = LlamaCppBackend()
examples = example_texts()
tmp = Path(tempfile.mkdtemp())
base = load_template("kshot")
head = "name: kshot-family\nversion: 1\ndescription: proto\nreasoning_tokens: 0\nanswer_cue: Action: {\n---\n"
tail = "Observation: $observation\n$debate\nAction: {"
generic = base.body.split("$task\n\n", 1)[1].rsplit("Observation: $observation", 1)[0]

def data(env, seed, episodes=30):
    out = tmp / f"{env}-{seed}"
    collect(CollectConfig(env=env, out=out, episodes=episodes, policy="skills", seed=seed))
    return Dataset.open(out)

def pick(ids, n):
    step = max(1, len(ids) // n)
    return ids[::step][:n]

def self_examples(env: str, dev_texts: set[str], task: str) -> list[tuple[str, str, float]]:
    """The family's own situations (collect seed 3000), answered by the default teacher (round 1):
    its most confident answer per option, at most 4, none an evaluated text."""
    pool = data(env, 3000)
    pctx = distinct_contexts(pool)
    spec = make_spec(LabelConfig(data=tmp, rounds=1, length_norm=True), base, backend.name, backend.sha256)
    teacher = Teacher(backend, base, spec, task)
    cands = []
    seen_text = set()
    for cid in pick(sorted(pctx), 24):
        texts, opts = pctx[cid]
        for one in teacher.label(cid, texts, opts).labels:
            text = texts[one.agent]
            if text in dev_texts or text in examples or text in seen_text:
                continue
            seen_text.add(text)
            cands.append((float(max(one.probs)), text, one.choice))
    cands.sort(reverse=True)
    shots, used = [], set()
    for p, text, choice in cands:  # most confident first, one per choice verb+object
        if choice in used:
            continue
        used.add(choice)
        shots.append((text, choice, p))
        if len(shots) == 4:
            break
    return shots


results = {}
for env in args.envs:
    t0 = time.perf_counter()
    dev = data(env, args.seed)
    family = resolve(env).family
    task = task_for(family, dev.manifest["env"]["kwargs"])
    hand = HAND[family]
    dctx = distinct_contexts(dev)
    ids = sorted(c for c, (texts, _) in dctx.items() if not set(texts) & (examples | {t for t, _ in hand}))
    chosen = pick(ids, 12)
    dev_texts = {t for c in chosen for t in dctx[c][0]}
    targets = oracle_targets(dev)
    want = args.variants or ["default", "family 4", "generic 4 + family 4", "hand-written 4",
                             "generic 4 + hand-written 4"]
    shots = []
    if any("family" in v for v in want):
        shots = self_examples(env, dev_texts, task)
    fam = "".join(f"Observation: {t}\nAction: {{{c}}}\n\n" for t, c, _ in shots)
    handtext = "".join(f"Observation: {t}\nAction: {{{c}}}\n\n" for t, c in hand)
    variants = {"default": base,
                "family 4": parse_template(head + "$task\n\n" + fam + tail, "family"),
                "generic 4 + family 4": parse_template(head + "$task\n\n" + generic + fam + tail, "mixed"),
                "hand-written 4": parse_template(head + "$task\n\n" + handtext + tail, "hand"),
                "generic 4 + hand-written 4": parse_template(head + "$task\n\n" + generic + handtext + tail,
                                                             "generic+hand")}
    row = {"shots": shots}
    for name in want:
        tmpl = variants[name]
        spec = make_spec(LabelConfig(data=tmp, rounds=1, length_norm=True), tmpl, backend.name, backend.sha256)
        teacher = Teacher(backend, tmpl, spec, task)
        got = {}
        for cid in chosen:
            texts, opts = dctx[cid]
            for one in teacher.label(cid, texts, opts).labels:
                got[(cid, one.agent)] = (one.options, one.probs)
        a = agreement(got, targets)
        row[name] = {"top1": a.top1, "mean_p": float(a.mean_p), "n": a.n}
    results[env] = row
    print(env, {k: v for k, v in row.items() if k != "shots"}, f"{time.perf_counter() - t0:.0f}s", flush=True)
if args.out:
    args.out.write_text(json.dumps({"seed": args.seed, "envs": results}, indent=1))

