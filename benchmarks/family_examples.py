"""Prototype (issue 14, part 4): k-shot examples drawn from the env family at hand, without the
chooser's labels -- the family's own situations (collect seed 3000: neither the development seeds
1000 nor the held-out 2000) answered by the model itself with the default template, its most
confident answers kept, one per option (at most 4). Compared on teacher_quality.py's development
situations (round 1, 12 per env) with the default template: "family 4" replaces the four fixed
examples with these, "generic 4 + family 4" adds them after the fixed ones.

    python benchmarks/family_examples.py [--out results.json]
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
args = parser.parse_args()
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

results = {}
for env in ENVS:
    t0 = time.perf_counter()
    dev = data(env, 1000)
    task = task_for(resolve(env).family, dev.manifest["env"]["kwargs"])
    dctx = distinct_contexts(dev)
    ids = sorted(c for c, (texts, _) in dctx.items() if not set(texts) & examples)
    chosen = pick(ids, 12)
    dev_texts = {t for c in chosen for t in dctx[c][0]}
    targets = oracle_targets(dev)
    # the family's own situations, other seeds, answered by the default teacher (round 1)
    pool = data(env, 3000)
    pctx = distinct_contexts(pool)
    spec = make_spec(LabelConfig(data=tmp, rounds=1, length_norm=True), base, backend.name, backend.sha256)
    teacher = Teacher(backend, base, spec, task)
    cands = []
    seen_text = set()
    for cid in pick(sorted(pctx), 24):
        texts, opts = pctx[cid]
        lab = teacher.label(cid, texts, opts)
        for one in lab.labels:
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
    fam = "".join(f"Observation: {t}\nAction: {{{c}}}\n\n" for t, c, _ in shots)
    variants = {"default": base,
                "family 4": parse_template(head + "$task\n\n" + fam + tail, "family"),
                "generic 4 + family 4": parse_template(head + "$task\n\n" + generic + fam + tail, "mixed")}
    row = {"shots": shots}
    for name, tmpl in variants.items():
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
    args.out.write_text(json.dumps(results, indent=1))
