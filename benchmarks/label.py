"""Benchmark: what ``label`` costs on top of the model itself.

With the embedded model, in one process:

- score mode, 1 round: seconds per (agent, round) label through ``llm4marl.pipeline.label``;
- raw: llama.cpp evaluating the same tokens (each label's prompt followed by its options' tokens,
  decoded from an empty cache in full batches), measured right after on the same prompts;
- their ratio (goal <= 1.5), and the same with ``--batch-options`` (a prompt's options decoded
  side by side in one batch; goal <= 1.2), with how often its choice is the rollback's;
- sample mode (10 samples) per label, and the cost factor of debate (2 rounds against 1);
- reuse: the same situations (2 rounds) labelled with every prompt asked each time it occurs
  against each distinct prompt asked once (the default), alternately, with the calls each made;
- HTTP: score mode through ``llm4marl serve`` (a separate process, the same threads) against
  in-process, per label, alternately (goal <= 1.3); ``--concurrency`` 1 against 4 on that server;
- kept header: the same situations labelled with the template's header kept in the cache from one
  prompt to the next (the default) and with every prompt evaluated from an empty cache, alternately,
  on RedBlueDoors-6x6 and LockedHallway-4Rooms (longer texts), 2 rounds; their labels must be equal;
- Ray: ``--ray local`` with 2 workers x 1 thread against in-process with 2 threads on the same
  situations of LockedHallway-2Rooms (many distinct prompts: RedBlueDoors' few make any job there
  mostly fixed cost), the whole job's throughput (goal >= 0.9); both again on a quarter of the
  situations, so that the difference of the two sizes gives each one's marginal throughput (what a
  longer job approaches) and Ray's fixed cost per run; and Ray's start-up alone (``ray.init`` to
  shutdown, no work).

    python benchmarks/label.py [--contexts 12] [--reuse-contexts 60] [--no-http] [--no-ray | --only-ray]
                               [--only-header [--header-contexts 40]]
"""

from __future__ import annotations

import argparse
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import duckdb

from llm4marl.datasets.store import Dataset
from llm4marl.pipeline.backends import LlamaCppBackend
from llm4marl.pipeline.collect import CollectConfig, collect
from llm4marl.pipeline.label import LabelConfig, distinct_contexts, label, make_spec
from llm4marl.pipeline.prompt import load_template, task_for
from llm4marl.pipeline.teacher import Teacher


class _Forget(dict):
    """A teacher memory that keeps nothing: every prompt is asked each time it occurs."""

    def __setitem__(self, key, value) -> None:
        pass


def reuse_seconds(backend: LlamaCppBackend, data: Path, contexts: int, reuse: bool) -> tuple[float, int]:
    template = load_template("kshot")
    spec = make_spec(LabelConfig(data=data, rounds=2), template, backend.name, backend.sha256)
    teacher = Teacher(backend, template, spec, task_for("redbluedoors", {}))
    if not reuse:
        teacher._answers = _Forget()
    items = list(distinct_contexts(Dataset.open(data)).items())[:contexts]
    start, calls = time.perf_counter(), 0
    for cid, (texts, options) in items:
        calls += len(teacher.label(cid, texts, options).calls)
    return time.perf_counter() - start, calls


def raw_seconds(backend: LlamaCppBackend, data: Path) -> tuple[float, int]:
    """llama.cpp alone on the tokens the labels needed: prompt + every option, one sequence."""
    rows = duckdb.sql(f"""select t.prompt, l.options from '{data}/transcripts/*.parquet' t
                          join '{data}/labels/*.parquet' l using (context_id, agent, round)""").fetchall()
    total, tokens = 0.0, 0
    for prompt, options in rows:
        seq = backend.tokenize(prompt + "".join(o + "}" for o in options))
        start = time.perf_counter()
        backend._prefill(seq)
        total += time.perf_counter() - start
        tokens += len(seq)
    return total, tokens


def serve(threads: int) -> tuple[subprocess.Popen, str]:
    """``llm4marl serve`` on the embedded model in its own process, on a free port."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cli = Path(sys.executable).with_name("llm4marl")
    proc = subprocess.Popen([str(cli), "serve", "--port", str(port), "--threads", str(threads)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    for _ in range(600):
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return proc, f"http://127.0.0.1:{port}"
        except OSError:
            time.sleep(0.2)
    proc.kill()
    raise SystemExit("llm4marl serve did not start")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--contexts", type=int, default=12)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--reuse-contexts", type=int, default=60)
    parser.add_argument("--no-http", action="store_true", help="skip the served-model figures")
    parser.add_argument("--no-ray", action="store_true", help="skip the Ray figures")
    parser.add_argument("--only-ray", action="store_true", help="only the Ray figures")
    parser.add_argument("--ray-contexts", type=int, default=96, help="situations of the Ray comparison")
    parser.add_argument("--only-header", action="store_true", help="only the kept-header figures")
    parser.add_argument("--header-contexts", type=int, default=40, help="situations of the kept-header comparison")
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp())
    base, hallway = tmp / "base", tmp / "hallway"
    collect(CollectConfig(env="RedBlueDoors-6x6", out=base, episodes=20, policy="skills", seed=7))
    backend = LlamaCppBackend()
    backend.score("warm up", [" a", " b"])

    def run(name: str, source: Path = base, **kw) -> tuple[float, int, Path]:
        data = tmp / name
        shutil.rmtree(data, ignore_errors=True)
        shutil.copytree(source, data)
        kw = {"limit": args.contexts, **kw}
        result = label(LabelConfig(data=data, **kw),
                       backend=None if kw.get("backend") == "openai" or kw.get("ray") else backend)
        n = duckdb.sql(f"select count(*) from '{data}/labels/*.parquet'").fetchall()[0][0]
        return result.seconds, n, data

    if args.only_ray:
        ray_figures(args, run, hallway)
        return
    if args.only_header:
        header_figures(args, run, backend, base, tmp)
        return
    ratios, per_label, raw_per_label, side_ratios = [], [], [], []
    for r in range(args.repeats):  # ours, raw, side by side, alternately: machine noise hits them alike
        ours, n, data = run(f"score{r}", rounds=1)
        raw, tokens = raw_seconds(backend, data)
        side, n_side, side_data = run(f"side{r}", rounds=1, batch_options=True)
        ratios.append(ours / raw)
        per_label.append(ours / n)
        raw_per_label.append(raw / n)
        side_ratios.append(side / n_side / (raw / n))
    pairs = duckdb.sql(f"""select a.choice = b.choice, a.probs, b.probs
                           from '{data}/labels/*.parquet' a join '{side_data}/labels/*.parquet' b
                           using (context_id, agent, round)""").fetchall()
    same = sum(p[0] for p in pairs) / len(pairs)
    p_diff = max(abs(x - y) for _, a, b in pairs for x, y in zip(a, b, strict=True))
    two, n2, _ = run("debate", rounds=2)
    one, n1, _ = run("single", rounds=1)
    sample, ns, _ = run("sample", rounds=1, mode="sample", samples=10)
    every, reused = [], []
    for _ in range(args.repeats):
        every.append(reuse_seconds(backend, base, args.reuse_contexts, reuse=False))
        reused.append(reuse_seconds(backend, base, args.reuse_contexts, reuse=True))
    http = []
    if not args.no_http:
        proc, url = serve(backend.n_threads)
        try:
            for r in range(args.repeats):  # in-process then HTTP, alternately
                local, n_local, _ = run(f"local{r}", rounds=1)
                served, n_http, _ = run(f"http{r}", rounds=1, backend="openai", base_url=url)
                four, n4, _ = run(f"http4-{r}", rounds=1, backend="openai", base_url=url, concurrency=4)
                http.append((served / n_http / (local / n_local), local / n_local, served / n_http, four / n4))
        finally:
            proc.terminate()
            proc.wait(timeout=30)
    print(f"{args.contexts} contexts of RedBlueDoors-6x6, embedded {backend.name}, {backend.n_threads} threads")
    print(f"score mode       {min(per_label):.3f} s per (agent, round) label (every label asked: see reuse)")
    print(f"raw llama.cpp    {min(raw_per_label):.3f} s for the same tokens ({tokens / n:.0f} tokens per label)")
    print(f"ratio            {min(ratios):.2f}  (runs: {', '.join(f'{x:.2f}' for x in ratios)}; goal <= 1.5)")
    print(f"batch options    {min(side_ratios):.2f}x raw (runs: {', '.join(f'{x:.2f}' for x in side_ratios)}; "
          f"goal <= 1.2); its choice is the rollback's on {same:.0%} of labels, probabilities within {p_diff:.3f}")
    print(f"sample mode      {sample / ns:.3f} s per label (10 samples)")
    print(f"debate           {two / one:.2f}x the time of one round for the same contexts "
          f"({n2 / n1:.0f}x the labels)")
    (t_every, c_every), (t_reuse, c_reuse) = min(every), min(reused)
    print(f"reuse            {t_every / t_reuse:.2f}x faster on {args.reuse_contexts} situations, 2 rounds: "
          f"{c_every} calls in {t_every:.0f} s asking every prompt, {c_reuse} in {t_reuse:.0f} s asking each once "
          f"(runs: {', '.join(f'{a[0]:.0f}/{b[0]:.0f} s' for a, b in zip(every, reused, strict=True))})")
    if http:
        best = min(http)
        print(f"HTTP score mode  {best[2]:.3f} s per label through llm4marl serve, {best[1]:.3f} in-process: "
              f"{best[0]:.2f}x (runs: {', '.join(f'{h[0]:.2f}' for h in http)}; goal <= 1.3)")
        print(f"--concurrency 4  {best[3]:.3f} s per label against one server: {best[2] / best[3]:.2f}x the "
              f"throughput of 1 (runs: {', '.join(f'{h[2] / h[3]:.2f}' for h in http)})")
    header_figures(args, run, backend, base, tmp)
    if not args.no_ray:
        ray_figures(args, run, hallway)


def header_figures(args: argparse.Namespace, run: Callable[..., tuple[float, int, Path]], backend: LlamaCppBackend,
                   base: Path, tmp: Path) -> None:
    """Kept header (the default) against every prompt from an empty cache, alternately, per env."""
    hall = tmp / "hall4"
    collect(CollectConfig(env="LockedHallway-4Rooms", out=hall, episodes=10, policy="skills", seed=7))
    for env, source in (("RedBlueDoors-6x6", base), ("LockedHallway-4Rooms", hall)):
        runs = []
        for r in range(args.repeats):
            kept, n, kept_data = run(f"kept{env}{r}", source, rounds=2, limit=args.header_contexts)
            backend.keep_header = False
            try:
                fresh, n_fresh, fresh_data = run(f"fresh{env}{r}", source, rounds=2, limit=args.header_contexts)
            finally:
                backend.keep_header = True
            query = "select context_id, agent, round, probs from '{}/labels/*.parquet' order by all"
            equal = duckdb.sql(query.format(kept_data)).fetchall() == duckdb.sql(query.format(fresh_data)).fetchall()
            runs.append((fresh / kept, kept / n, fresh / n_fresh, equal, n))
        best = max(runs)
        print(f"kept header      {env}: {best[1]:.3f} s per label against {best[2]:.3f} from an empty cache, "
              f"{best[0]:.2f}x faster ({best[4]} labels, 2 rounds; runs: {', '.join(f'{x[0]:.2f}' for x in runs)}); "
              f"labels equal to the bit: {all(x[3] for x in runs)}")


def ray_figures(args: argparse.Namespace, run: Callable[..., tuple[float, int, Path]], hallway: Path) -> None:
    import ray

    collect(CollectConfig(env="LockedHallway-2Rooms", out=hallway, episodes=10, policy="skills", seed=7))
    t = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    ray.shutdown()
    startup = time.perf_counter() - t
    big, small = args.ray_contexts, max(1, args.ray_contexts // 4)
    runs = []
    for r in range(args.repeats):  # in-process (2 threads) then Ray (2 x 1), alternately, two sizes
        times = {}
        for size in (big, small):
            times["local", size] = run(f"ray-local{r}-{size}", hallway, rounds=1, limit=size)[:2]
            times["ray", size] = run(f"ray{r}-{size}", hallway, rounds=1, limit=size, ray="local", workers=2)[:2]
        (local, n), (distributed, _) = times["local", big], times["ray", big]
        (local_s, n_s), (distributed_s, _) = times["local", small], times["ray", small]
        per_label = (distributed - distributed_s) / (n - n_s)  # Ray's marginal seconds per label
        runs.append((local / distributed, (local - local_s) / (distributed - distributed_s),
                     distributed_s - n_s * per_label, local, distributed, n))
    best = max(runs)
    print(f"Ray 2 x 1 thread {best[4]:.0f} s for {best[5]} labels ({big} situations of LockedHallway-2Rooms, start-up "
          f"and model loads included), in-process 2 threads {best[3]:.0f} s: {best[0]:.2f}x the throughput "
          f"(runs: {', '.join(f'{x[0]:.2f}' for x in runs)}; goal >= 0.9)")
    print(f"Ray marginal     {best[1]:.2f}x the in-process throughput beyond the first {small} situations "
          f"(runs: {', '.join(f'{x[1]:.2f}' for x in runs)}); Ray's fixed cost per run ~{best[2]:.1f} s "
          f"(runs: {', '.join(f'{x[2]:.1f}' for x in runs)}: start-up, actor pool, model loads)")
    print(f"Ray start-up     {startup:.1f} s (ray.init to shutdown, local, 2 CPUs)")

if __name__ == "__main__":
    main()
