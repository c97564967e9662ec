"""The ``llm4marl`` command: parses, calls one library function per verb, prints.

    llm4marl envs
    llm4marl collect --env RedBlueDoors-6x6 --episodes 50 --policy skills --out data/rbd
"""

from __future__ import annotations

import functools
import io
import json
import logging
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table
from rich.text import Text

from llm4marl.errors import UserError

app = typer.Typer(
    name="llm4marl",
    help="An LLM as a policy prior for multi-agent RL: collect | label | train | eval | report.",
    no_args_is_help=True,
    add_completion=False,
    rich_markup_mode="rich",
)
console = Console(soft_wrap=True)  # summary lines stay whole (grep, logs); tables wrap on their own
err_console = Console(stderr=True, soft_wrap=True)
F = TypeVar("F", bound=Callable[..., Any])
FAILED_SHOWN = 10  # eval prints the seeds of this many failed episodes per mode


def _user_errors(fn: F) -> F:
    """Print a :class:`UserError` as one clear line and exit 2, never a traceback."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except UserError as e:
            err_console.print(f"[bold red]error:[/] {escape(str(e))}", highlight=False)
            raise typer.Exit(2) from None

    return wrapper  # type: ignore[return-value]


class _Progress(Progress):
    """A progress bar that shows up at its first update: an error before any work is one line."""

    def __enter__(self) -> _Progress:
        return self

    def update(self, *args: Any, **kwargs: Any) -> None:
        if not self.live.is_started:
            self.start()
        super().update(*args, **kwargs)


class _ConsoleLog(logging.Handler):
    """The library's warnings, printed above any live progress bar."""

    def emit(self, record: logging.LogRecord) -> None:
        err_console.print(f"[yellow]warning:[/] {record.getMessage()}", highlight=False)


_library_log = logging.getLogger("llm4marl")
_library_log.addHandler(_ConsoleLog())
_library_log.propagate = False


def _parse_env_args(items: list[str]) -> dict[str, Any]:
    """``["agents=3", "max_steps=200"]`` -> ``{"agents": 3, "max_steps": 200}`` (JSON values)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise UserError(f"--env-arg takes KEY=VALUE (e.g. agents=3), got {item!r}.")
        try:
            out[key] = json.loads(raw)
        except json.JSONDecodeError:
            out[key] = raw
    return out


EnvOpt = Annotated[str, typer.Option(
    "--env", "-e", help="Env id (see `llm4marl envs`); a bare name is its newest version.")]
EnvArgsOpt = Annotated[list[str] | None, typer.Option(
    "--env-arg", help="Env keyword argument KEY=VALUE; repeatable (agents=3).")]
SeedOpt = Annotated[int, typer.Option("--seed", "-s", help="Seed: the same seed reproduces the same data.")]


@app.command()
def envs() -> None:
    """List the env ids, one line each."""
    from llm4marl.envs import specs

    table = Table(show_header=True, header_style="bold", box=None)
    table.add_column("id")
    table.add_column("agents", justify="right")
    table.add_column("what it is")
    for spec in specs():
        table.add_row(spec.id, str(spec.defaults.get("agents", 1)), spec.summary)
    console.print(table)


@app.command(epilog="""Examples:

  llm4marl collect --env RedBlueDoors-6x6 --episodes 50 --out data/rbd

  llm4marl collect --env LockedHallway-2Rooms --policy mixed --seed 1 --out data/lh2   (appends a run)

  llm4marl collect --env SimpleDoorKey --env-arg agent_view_size=5 --out data/dk
""")
@_user_errors
def collect(
    env: EnvOpt,
    out: Annotated[Path, typer.Option("--out", "-o", help="Dataset directory: created, or appended to.")],
    episodes: Annotated[int, typer.Option("--episodes", "-n", help="Episodes in this run.")] = 20,
    policy: Annotated[str, typer.Option(help="random | skills | mixed | oracle")] = "skills",
    seed: SeedOpt = 0,
    env_arg: EnvArgsOpt = None,
    option_steps: Annotated[int, typer.Option(help="skills/mixed: max steps per option.")] = 20,
    primitive_prob: Annotated[float, typer.Option(help="mixed: chance of a random primitive action per step.")] = 0.3,
    text: Annotated[int, typer.Option(help="Text version of c(s): 1 (the paper's form) or 2 (adds which agent "
                                           "is nearest to each door and key; multi-agent envs).")] = 1,
) -> None:
    """Roll out exploratory policies and store every agent-step as Parquet (stage one).

    Rerunning the same command resumes it (stored episodes are skipped); another --seed or
    --policy appends a new run to the same dataset.
    """
    from llm4marl.pipeline.collect import CollectConfig
    from llm4marl.pipeline.collect import collect as run_collect

    config = CollectConfig(env=env, out=out, episodes=episodes, policy=policy, seed=seed,
                           env_kwargs=_parse_env_args(env_arg or []), option_steps=option_steps,
                           primitive_prob=primitive_prob, text=text)
    progress = _Progress(
        TextColumn("[bold]collect[/] {task.description}"), BarColumn(), MofNCompleteColumn(),
        TextColumn("episodes"), TextColumn("{task.fields[rate]}"), TimeElapsedColumn(),
        console=err_console,
    )
    with progress:
        task = progress.add_task(config.run, total=None, rate="")
        t0 = time.perf_counter()

        def on_episode(done: int, total: int, steps: int) -> None:
            rate = f"{steps / (time.perf_counter() - t0):,.0f} agent-steps/s"
            progress.update(task, completed=done, total=total, rate=rate)

        try:
            result = run_collect(config, on_episode=on_episode)
        except KeyboardInterrupt:
            progress.stop()
            err_console.print(f"[yellow]interrupted:[/] whole parts are kept in {out}; "
                              "rerun the same command to resume.")
            raise typer.Exit(130) from None
    counts = result.manifest["counts"]
    skipped = f", {result.episodes_skipped} already there" if result.episodes_skipped else ""
    console.print(
        f"[green]wrote[/] {result.episodes_written} episodes ({result.agent_steps:,} agent-steps, "
        f"{result.agent_steps_per_second:,.0f}/s) of run {result.run} to {result.out}{skipped}; "
        f"the dataset holds {counts['episodes']} episodes, {counts['observation_rows']:,} rows."
    )


@app.command(epilog="""Examples:

  llm4marl label data/rbd                                  (embedded Gemma 3 270M, score mode, 2 debate rounds)

  llm4marl label data/lh4 --rounds 1 --limit 300     (--prompt auto: kshot-lockedhallway-8b on LockedHallway-4Rooms)

  llm4marl label data/rbd --model ~/models/qwen2.5-7b-q4_k_m.gguf --rounds 3 --prompt my-examples.txt

  llm4marl label data/rbd --backend openai --base-url http://127.0.0.1:8000 --concurrency 8
                                        (a served model: `llm4marl serve`, vLLM, python -m llama_cpp.server)

  llm4marl label data/rbd --mode sample --samples 10 --backend openai --base-url http://127.0.0.1:8000

  llm4marl label data/rbd --shard 0/4        (on four machines: 0/4 .. 3/4, same dataset)

  llm4marl label data/rbd --ray local --workers 2          (a Ray actor pool here: 2 models, 1 thread each)

  llm4marl label data/rbd --ray auto --workers 16 --backend openai --base-url http://vllm:8000
""")
@_user_errors
def label(
    data: Annotated[Path, typer.Argument(help="Dataset directory (from `llm4marl collect`).")],
    model: Annotated[Path | None, typer.Option(help="A GGUF file; default: the embedded Gemma 3 270M.")] = None,
    backend: Annotated[str, typer.Option(help="llama (in-process) | openai (an OpenAI-compatible server).")] = "llama",
    base_url: Annotated[str | None, typer.Option(help="openai: the server, e.g. http://127.0.0.1:8000")] = None,
    model_name: Annotated[str | None, typer.Option(help="openai: the served model id.")] = None,
    prompt: Annotated[str, typer.Option(help="Template: auto (the one measured best on this env: "
                                        "kshot-lockedhallway on LockedHallway-2Rooms, kshot-lockedhallway-8b on "
                                        "-4Rooms, kshot-blockedunlockpickup on BlockedUnlockPickup, "
                                        "kshot-open-last-lava on LavaDoorKey, kshot elsewhere) | kshot | zeroshot | "
                                        "options | cot | kshot-open-last | kshot-lockedhallway | "
                                        "kshot-lockedhallway-8b | kshot-blockedunlockpickup | kshot-open-last-lava "
                                        "(hand-written examples of one env family), or a file.")] = "auto",
    mode: Annotated[str, typer.Option(help="score (exact option likelihoods) | sample (parse N replies).")] = "score",
    rounds: Annotated[int, typer.Option(help="Debate rounds; 1 = no debate.")] = 2,
    aggregate: Annotated[str, typer.Option(
        help="Teacher = last round | mean over rounds | first round (no debate).")] = "last",
    length_norm: Annotated[bool, typer.Option("--length-norm/--no-length-norm",
                                              help="score: per-token likelihood.")] = True,
    order_average: Annotated[int, typer.Option(help="score: rotations of listed options averaged.")] = 1,
    batch_options: Annotated[bool, typer.Option(
        "--batch-options/--no-batch-options",
        help="score: decode a prompt's options side by side in one batch (faster; scores differ by "
             "llama.cpp's batching noise, so it is a teacher of its own).")] = False,
    calibrate: Annotated[str, typer.Option(
        help="score: subtract each option's value on a content-free observation: none | na (\"N/A\") | "
             "premise (\"You are agent i.\").")] = "none",
    debate: Annotated[str, typer.Option(
        help="How a debate round tells an agent the others' last choices: performs (\"Agent 2 performs open red "
             "door.\", the paper's) | plans (\"Agent 2 is going to open the red door.\") | distribution "
             "(\"Agent 2 is likely to open the red door (60 %) or explore (30 %).\") | conflicts (only an agent "
             "that chose the errand a surer agent chose is told that agent's plan and asked again; the others' "
             "answers stand).")] = "performs",
    samples: Annotated[int, typer.Option(help="sample: replies per agent and round.")] = 10,
    temperature: Annotated[float, typer.Option(help="sample: temperature.")] = 1.0,
    max_retries: Annotated[int, typer.Option(help="sample: extra asks after an invalid reply.")] = 3,
    seed: SeedOpt = 0,
    shard: Annotated[str, typer.Option(help="i/n: label only shard i of n.")] = "0/1",
    n_ctx: Annotated[int, typer.Option(help="Context window in tokens.")] = 2048,
    threads: Annotated[int | None, typer.Option(help="llama.cpp threads (default: all cores).")] = None,
    limit: Annotated[int | None, typer.Option(help="Label at most this many contexts (the most visited).")] = None,
    concurrency: Annotated[int, typer.Option(help="openai: contexts asked at once (servers batch them).")] = 1,
    ray: Annotated[str | None, typer.Option(
        help="Label on Ray (pip install 'llm4marl[ray]'): local (start one here) | auto | ray://HOST:10001.")] = None,
    workers: Annotated[int, typer.Option(help="ray: actors, each one teacher (--threads each, default 1).")] = 2,
) -> None:
    """Ask the LLM what each agent should do in every distinct situation (stage two).

    Only situations not yet labelled by the same teacher are asked: a rerun makes no LLM call, and
    an interrupted run resumes. Debate transcripts land in transcripts/; query them with
    `llm4marl sql`.
    """
    from llm4marl.pipeline.label import LabelConfig, parse_shard
    from llm4marl.pipeline.label import label as run_label

    config = LabelConfig(data=data, model=model, backend=backend, base_url=base_url, model_name=model_name,
                         prompt=prompt, mode=mode, rounds=rounds, aggregate=aggregate, length_norm=length_norm,
                         order_average=order_average, batch_options=batch_options, calibrate=calibrate, debate=debate,
                         samples=samples,
                         temperature=temperature,
                         max_retries=max_retries, seed=seed, shard=parse_shard(shard), n_ctx=n_ctx,
                         threads=threads, limit=limit, concurrency=concurrency, ray=ray, workers=workers)
    progress = _Progress(TextColumn("[bold]label[/]"), BarColumn(), MofNCompleteColumn(), TextColumn("contexts"),
                        TextColumn("{task.fields[calls]}"), TimeElapsedColumn(), console=err_console)
    with progress:
        task = progress.add_task("label", total=None, calls="")

        def on_progress(done: int, total: int, calls: int) -> None:
            progress.update(task, completed=done, total=total, calls=f"{calls} LLM calls")

        try:
            result = run_label(config, on_progress=on_progress)
        except KeyboardInterrupt:
            progress.stop()
            err_console.print(f"[yellow]interrupted:[/] whole batches are kept in {data}; rerun to resume.")
            raise typer.Exit(130) from None
    invalid = f", {result.invalid} with no valid reply (uniform)" if result.invalid else ""
    reused = f" ({result.reused} answers reused from identical prompts)" if result.reused else ""
    console.print(
        f"[green]teacher {result.teacher_id}[/] ({result.prompt.removeprefix('builtin:')}): labelled "
        f"{result.contexts_labelled} contexts with "
        f"{result.llm_calls} LLM calls{reused} in {result.seconds:.1f}s{invalid}; {result.contexts_done_before} were "
        f"already labelled; {result.contexts_total} in this shard.")
    for owner, n in sorted(result.elsewhere.items()):
        console.print(f"[yellow]{n} contexts were left to another label run on this store ({owner}), which had "
                      "claimed them; rerun after it ends to check nothing is missing.[/]")


@app.command(epilog="""Examples:

  llm4marl serve                                   (the embedded model on http://127.0.0.1:8000)

  llm4marl serve --model ~/models/qwen2.5-7b-q4_k_m.gguf --port 8080 --threads 8

  then: llm4marl label data/rbd --backend openai --base-url http://127.0.0.1:8000
""")
@_user_errors
def serve(
    model: Annotated[Path | None, typer.Option(help="A GGUF file; default: the embedded Gemma 3 270M.")] = None,
    host: Annotated[str, typer.Option(help="Address to listen on (0.0.0.0: every interface).")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="Port to listen on.")] = 8000,
    n_ctx: Annotated[int, typer.Option(help="Context window in tokens.")] = 2048,
    threads: Annotated[int | None, typer.Option(help="llama.cpp threads (default: all cores).")] = None,
) -> None:
    """Serve a GGUF over OpenAI-compatible HTTP (/v1/completions, /v1/models) for `label --backend openai`.

    Runs the in-process backend, so options scored over HTTP get the in-process scores to the bit
    and labels the same teacher id. Score mode sends each situation's prompts as one request; a
    label run's --concurrency queues them here (one at a time holds the model). Stop with Ctrl-C.
    """
    from llm4marl.pipeline.backends import LlamaCppBackend
    from llm4marl.pipeline.serve import make_server

    backend = LlamaCppBackend(model, n_ctx=n_ctx, n_threads=threads)
    try:
        server = make_server(backend, host, port)
    except OSError as e:
        raise UserError(f"cannot listen on {host}:{port} ({e.strerror}); pick another --port.") from None
    console.print(f"[green]serving {backend.name}[/] on http://{host}:{port}/v1 (Ctrl-C stops)")
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()


@app.command(epilog="""Examples:

  llm4marl sql data/rbd                                         (lists the views and their columns)

  llm4marl sql data/rbd "select * from debate where changed"

  llm4marl sql data/rbd "select choice, count(*) from labels group by all" --format csv
""")
@_user_errors
def sql(
    data: Annotated[Path, typer.Argument(help="Dataset directory.")],
    query: Annotated[str | None, typer.Argument(
        help="SQL over the views observations, labels, transcripts, debate.")] = None,
    format: Annotated[str, typer.Option("--format", "-f", help="table | csv | json")] = "table",
    max_rows: Annotated[int, typer.Option(help="table: rows shown at most.")] = 50,
) -> None:
    """Query a dataset with DuckDB (views: observations, labels, transcripts, debate)."""
    from llm4marl.datasets.store import Dataset
    from llm4marl.datasets.views import connect, describe_views
    from llm4marl.datasets.views import query as run_query

    if format not in ("table", "csv", "json"):
        raise UserError(f"unknown --format {format!r}; choose table, csv or json.")
    dataset = Dataset.open(data)
    if query is None:
        table = Table(title=f"views of {data}", box=None, header_style="bold")
        table.add_column("view")
        table.add_column("columns", overflow="fold")
        for name, cols in describe_views(connect(dataset)):
            table.add_row(name, cols)
        console.print(table)
        return
    result = run_query(dataset, query)
    if format == "csv":
        import pyarrow.csv as pacsv

        sink = io.BytesIO()
        pacsv.write_csv(result, sink)
        sys.stdout.write(sink.getvalue().decode())
    elif format == "json":
        sys.stdout.write(json.dumps(result.to_pylist(), default=str) + "\n")
    else:
        table = Table(box=None, header_style="bold")
        for name in result.column_names:
            table.add_column(name, overflow="fold")
        for row in result.slice(0, max_rows).to_pylist():
            table.add_row(*(Text(_cell(v)) for v in row.values()))  # Text: "[a, b]" is no markup
        console.print(table)
        if result.num_rows > max_rows:
            console.print(f"[dim]{result.num_rows - max_rows} more rows (--max-rows, or --format csv)[/]")


@app.command(epilog="""Examples:

  llm4marl train --env RedBlueDoors-6x6 --out runs/mappo                       (plain MAPPO, lambda = 0)

  llm4marl train --env RedBlueDoors-6x6 --labels data/rbd --out runs/llm       (distilled from the LLM labels, less
                                       the options its exploratory episodes show to fail, sharpened where any do)

  llm4marl train --env RedBlueDoors-6x6 --labels data/rbd --no-avoid-failures --teacher-temperature 1 --out runs/raw
                                       (the LLM's labels exactly as they are stored)

  llm4marl train --env RedBlueDoors-6x6 --teacher uniform --out runs/uniform   (control: the skills alone)

  llm4marl train --env RedBlueDoors-6x6 --teacher oracle:0.5 --out runs/o50    (control: a teacher of known accuracy)

  llm4marl train --env RedBlueDoors-6x6 --teacher oracle-local --out runs/ol   (a perfect teacher it can predict)

  llm4marl train --labels data/rbd --teacher oracle-local --teach-only labelled --out runs/olc
                                       (the same, only where the LLM has labels: its coverage, a perfect teacher;
                                        --teach-only visited:2000: the dataset's 2,000 most visited situations;
                                        it grows as a refresh would label, unless --no-refresh)

  llm4marl train --resume runs/llm --total-steps 1000000                       (continue, or extend)

  llm4marl train --env RedBlueDoors-6x6 --out runs/mlp --actor view --hidden 64 --entropy-coef 0.01 --distill-epochs 0
  --adv-norm batch --value-clip    (MAPPO's own student: the defaults before the student measurements)
""")
@_user_errors
def train(
    env: Annotated[str | None, typer.Option(
        "--env", "-e", help="Env id (default with --labels: the dataset's; not needed with --resume).")] = None,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Run directory.")] = None,
    env_arg: Annotated[list[str] | None, typer.Option(
        "--env-arg", help="Env keyword argument KEY=VALUE; repeatable (default with --labels: the dataset's).")] = None,
    labels: Annotated[Path | None, typer.Option(help="A labelled dataset of the same env.")] = None,
    teacher: Annotated[str | None, typer.Option(
        help="labels | uniform | oracle | oracle:P | oracle-local | oracle-local:P (oracle: the scripted chooser, "
             "which reads the full state; oracle-local: one that decides on each agent's own memory; default: "
             "labels with --labels, else none).")] = None,
    teacher_coef: Annotated[float | None, typer.Option(help="lambda_0 of the KL term; 0 = plain MAPPO.")] = None,
    teacher_temperature: Annotated[float | None, typer.Option(
        help="Raise the teacher's option probabilities to 1/T and renormalise: below 1 sharpens an unsure "
             "teacher, 1 keeps it as labelled (default: 0.25 in an env where --avoid-failures took an option "
             "out, else 1).")] = None,
    avoid_failures: Annotated[bool | None, typer.Option(
        "--avoid-failures/--no-avoid-failures",
        help="Take out of the teacher, in each situation, the options that ended --labels' exploratory episodes "
             "in failure there (the env's word, not a teacher's; default: on for the LLM's labels, off for "
             "--teacher uniform/oracle, where it can be turned on).")] = None,
    teach_only: Annotated[str | None, typer.Option(
        help="Keep a control (--teacher uniform, oracle, oracle-local...) to some situations of --labels: labelled "
             "(those it has labels for: the LLM's coverage with the control's choices) | visited:N (its N most "
             "visited; default: everywhere). With --refresh (the default) the situations a refresh would "
             "label join them as training goes, as many per iteration (--refresh-contexts), at no cost: "
             "--no-refresh keeps them fixed.")] = None,
    sharpen_where: Annotated[str | None, typer.Option(
        help="Where --teacher-temperature acts: everywhere (default) | failing-envs (all of the env if "
             "--avoid-failures took anything out of it, else nowhere) | failing-situations (only where it "
             "took something out).")] = None,
    anneal_steps: Annotated[int | None, typer.Option(
        help="Env steps over which lambda decays to 0 (default: a tenth of --total-steps).")] = None,
    total_steps: Annotated[int | None, typer.Option(help="Env steps in all.")] = None,
    num_envs: Annotated[int | None, typer.Option(help="Envs stepped per iteration.")] = None,
    actor: Annotated[str | None, typer.Option(
        help="The actor: auto (default: gru-visits with one agent, gru with more) | gru (local view, MLP, GRU) | "
             "gru-visits (gru, plus how often the agent stood here before: breaks greedy loops) | gru-visits-log "
             "(gru-visits, plus that count uncapped on a log scale) | view (local "
             "view, MLP) | map (its remembered map, CNN).")] = None,
    hidden: Annotated[int | None, typer.Option(help="Hidden units of actor and critic (default 128).")] = None,
    epochs: Annotated[int | None, typer.Option(help="PPO epochs per batch (default 5).")] = None,
    minibatches: Annotated[int | None, typer.Option(
        help="PPO minibatches per epoch (default 1; 4 learns the multi-agent envs in fewer env steps).")] = None,
    entropy_coef: Annotated[float | None, typer.Option(help="Entropy bonus (default 0; MAPPO's is 0.01).")] = None,
    lr: Annotated[float | None, typer.Option(help="Adam step size (default 5e-4).")] = None,
    anneal_lr: Annotated[bool | None, typer.Option(
        "--anneal-lr/--no-anneal-lr", help="The PPO step size linear from --lr to 0 at --total-steps, as "
        "CleanRL does (default: off).")] = None,
    target_kl: Annotated[float | None, typer.Option(
        help="Stop a batch's PPO epochs before a gradient step whose minibatch has drifted more than this "
             "(approximate KL) from the rollout policy (default 0: off; e.g. 0.02).")] = None,
    schedule: Annotated[str | None, typer.Option(
        help="lambda_t: linear | llm4teach | adaptive | plateau | situation (a linear anneal per situation, "
             "from when the student first meets it).")] = None,
    distill_epochs: Annotated[int | None, typer.Option(
        help="Extra actor-only passes of the KL term over each batch's labelled steps (default 10).")] = None,
    advisor: Annotated[float | None, typer.Option(
        help="ADVISOR's alpha: weight each labelled step's KL by exp(-alpha KL(teacher || an imitation-only head)) "
             "and its RL loss by the rest, so RL decides where the teacher cannot be followed (default 0: off).")
    ] = None,
    jump_start: Annotated[int | None, typer.Option(
        help="Jump-Start RL: the teacher acts for the first H steps of every episode, H shrinking to 0 at "
             "--anneal-steps; those steps train the KL term only (default 0: off).")] = None,
    seed: Annotated[int | None, typer.Option(
        "--seed", "-s", help="Seed: the same seed and --threads on the same machine, the same run.")] = None,
    adv_norm: Annotated[str | None, typer.Option(
        help="Advantage scaling: off (as GAE gives them, the default) | batch (zero mean, unit std per "
             "batch; MAPPO's) | return (divided by the return's running std).")] = None,
    no_adv_norm: Annotated[bool, typer.Option("--no-adv-norm", hidden=True, help="= --adv-norm off.")] = False,
    value_clip: Annotated[bool | None, typer.Option(
        "--value-clip/--no-value-clip",
        help="Clip the critic's value around the rollout's by the PPO clip (MAPPO's; default: off).")] = None,
    threads: Annotated[int | None, typer.Option(
        help="Torch threads (default: torch's, the cores); recorded in config.json, kept by --resume.")] = None,
    fused_input: Annotated[bool | None, typer.Option(
        "--fused-input/--no-fused-input",
        help="Each network's input LayerNorm and first layer as one product (default: on, faster); off "
             "reproduces runs made before 2026-12-20 to the digit.")] = None,
    refresh: Annotated[bool | None, typer.Option(
        "--refresh/--no-refresh", help="Label situations the store lacks during training (default: on).")] = None,
    refresh_contexts: Annotated[int | None, typer.Option(
        help="With --refresh: the most situations labelled per iteration, most missed first (default: 16).")
    ] = None,
    aggregate: Annotated[str | None, typer.Option(
        help="The labels' debate rounds: last | mean | first (= no debate); default: the label run's.")] = None,
    label: Annotated[str | None, typer.Option(help="The run's group name in reports (default: e.g. MAPPO+labels).")
                     ] = None,
    config: Annotated[Path | None, typer.Option(help="A TOML file of these settings; flags override it.")] = None,
    resume: Annotated[Path | None, typer.Option(help="Continue the run in this directory.")] = None,
) -> None:
    """Train MAPPO with a KL term toward the teacher, annealed to zero (stage three).

    Writes RUN/config.json, RUN/metrics.parquet (one row per iteration) and checkpoints; Ctrl-C
    keeps the last iteration, and --resume RUN continues exactly where it stopped.
    """
    import tomllib

    from llm4marl.distill.train import TrainConfig
    from llm4marl.distill.train import train as run_train

    settings: dict[str, Any] = {}
    if config is not None:
        try:
            settings = tomllib.loads(config.read_text())
        except (OSError, tomllib.TOMLDecodeError) as e:
            raise UserError(f"cannot read --config {config}: {e}") from None
    flags = {"env": env, "out": out, "labels": labels, "teacher": teacher, "teacher_coef": teacher_coef,
             "teacher_temperature": teacher_temperature, "avoid_failures": avoid_failures,
             "sharpen_where": sharpen_where, "teach_only": teach_only,
             "anneal_steps": anneal_steps, "total_steps": total_steps, "num_envs": num_envs, "seed": seed,
             "actor": actor, "hidden": hidden, "epochs": epochs, "minibatches": minibatches,
             "entropy_coef": entropy_coef, "lr": lr, "anneal_lr": anneal_lr, "target_kl": target_kl,
             "threads": threads, "fused_input": fused_input, "value_clip": value_clip, "adv_norm": adv_norm,
             "schedule": schedule,
             "distill_epochs": distill_epochs,
             "advisor": advisor, "jump_start": jump_start, "refresh": refresh,
             "refresh_contexts": refresh_contexts, "aggregate": aggregate, "label": label}
    if no_adv_norm:
        flags["adv_norm"] = "off"
    settings.update({k: v for k, v in flags.items() if v is not None})
    if env_arg:
        settings["env_kwargs"] = _parse_env_args(env_arg)
    if "env" not in settings and settings.get("labels") is not None and resume is None:
        from llm4marl.datasets.store import Dataset

        settings["env"] = Dataset.open(Path(settings["labels"])).manifest["env"]["id"]
    if resume is not None:
        settings.setdefault("env", "-")
        settings["out"] = resume
    unknown = set(settings) - set(TrainConfig.__dataclass_fields__)
    if unknown:
        raise UserError(f"unknown setting(s) in --config: {', '.join(sorted(unknown))}.")
    if "env" not in settings or "out" not in settings:
        raise UserError("train needs --env and --out (or --resume RUN).")
    settings["out"] = Path(settings["out"])
    if settings.get("labels") is not None:
        settings["labels"] = Path(settings["labels"])
    cfg = TrainConfig(**settings)
    progress = _Progress(TextColumn("[bold]train[/]"), BarColumn(), MofNCompleteColumn(), TextColumn("iterations"),
                        TextColumn("{task.fields[live]}"), TimeElapsedColumn(), console=err_console)
    with progress:
        task = progress.add_task("train", total=None, live="")

        def on_iteration(row: dict[str, float], total: int) -> None:
            live = (f"steps {row['env_steps']:,.0f}  success {row['success_rate']:.2f}  "
                    f"return {row['mean_return']:.3f}  KL {row['kl_to_teacher']:.3f}  "
                    f"lambda {row['teacher_coef']:.2f}  {row['sps']:,.0f} sps")
            progress.update(task, completed=row["iteration"], total=total, live=live)

        try:
            result = run_train(cfg, resume=resume is not None, on_iteration=on_iteration)
        except KeyboardInterrupt:
            progress.stop()
            err_console.print(f"[yellow]interrupted:[/] the last iteration is saved in {cfg.out}; "
                              f"continue with --resume {cfg.out}.")
            raise typer.Exit(130) from None
    last = result.metrics[-1] if result.metrics else {}
    console.print(f"[green]trained[/] {result.iterations} iterations ({result.env_steps:,} env steps) in "
                  f"{result.seconds:.0f}s into {result.out}; last eval success "
                  f"{last.get('eval_success_rate', float('nan')):.2f}.")


@app.command("eval", epilog="""Examples:

  llm4marl eval runs/llm                                     (the trained policy, greedy and sampled, 100 episodes)

  llm4marl eval runs/llm --checkpoint best --episodes 200 --seed 7

  llm4marl eval runs/llm --seed 20080 --episodes 1 --out /tmp/one   (one failed episode again; runs/llm/eval.json stays)

  llm4marl eval --teacher data/rbd --out runs/teacher        (the LLM teacher alone, acting with pi_T)

  llm4marl eval --teacher data/rbd --avoid-failures --out runs/teacher-af   (less the options that fail, sharpened
                                                                           as train does by default)

  llm4marl eval --env RedBlueDoors-6x6 --teacher uniform --out runs/uniform-alone

  llm4marl eval --env RedBlueDoors-6x6 --oracle --out runs/oracle-alone   (the scripted chooser of stage one)
""")
@_user_errors
def evaluate(
    run: Annotated[Path | None, typer.Argument(help="A training run directory (writes RUN/eval.json).")] = None,
    episodes: Annotated[int, typer.Option("--episodes", "-n", help="Episodes per mode.")] = 100,
    seed: Annotated[int, typer.Option("--seed", "-s", help="First episode seed (then seed+1, ...).")] = 20_000,
    checkpoint: Annotated[str, typer.Option(help="latest | best (by training's greedy eval).")] = "latest",
    teacher: Annotated[str | None, typer.Option(
        help="The teacher alone: a labelled dataset DIR, or uniform | oracle[-local][:P] (with --env).")] = None,
    oracle: Annotated[bool, typer.Option("--oracle", help="Evaluate the scripted chooser (with --env).")] = False,
    env: Annotated[str | None, typer.Option("--env", "-e", help="Env id, for --teacher CONTROL and --oracle.")] = None,
    out: Annotated[Path | None, typer.Option(
        "--out", "-o", help="Where eval.json goes (a RUN's: RUN/eval.json unless given; --teacher, --oracle: "
        "needed).")] = None,
    teacher_id: Annotated[str | None, typer.Option(help="--teacher DATA: which of its teachers, if it has several.")
                          ] = None,
    env_arg: Annotated[list[str] | None, typer.Option(
        "--env-arg", help="--teacher, --oracle: env keyword argument KEY=VALUE (default with --teacher DATA: "
        "the dataset's).")] = None,
    avoid_failures: Annotated[bool, typer.Option(
        help="--teacher DATA: without the options DATA's exploratory episodes show to fail (as train does by "
             "default; default here: the teacher as labelled).")] = False,
    teacher_temperature: Annotated[float | None, typer.Option(
        help="--teacher: its option probabilities ** (1/T) (default 1; with --avoid-failures as train "
             "resolves it: 0.25 where an option was taken out, else 1).")] = None,
) -> None:
    """Evaluate a trained policy, the teacher alone, or the scripted chooser on fixed seeds.

    Success rate with its 95 % interval, mean return and episode length, greedy and sampled.

    Prints a table and writes eval.json, which `llm4marl report` reads.
    """
    from llm4marl.distill import evaluate as ev

    if sum(x is not None and x is not False for x in (run, teacher, oracle or None)) != 1:
        raise UserError("eval takes one of: a RUN directory, --teacher DATA|CONTROL, or --oracle.")
    env_kwargs = _parse_env_args(env_arg or [])
    if run is not None:
        if env_kwargs:
            raise UserError("eval RUN plays the env the run was trained on; --env-arg is for --teacher and --oracle.")
        results = ev.evaluate_run(run, episodes, seed, checkpoint, save=out is None)
        where = run / ev.EVAL_FILE if out is None else out / ev.EVAL_FILE
        if out is not None:  # the run's own eval.json (what report reads) stays as it was
            ev.save_results(where, results, {"run": str(run), "checkpoint": checkpoint})
    else:
        if out is None:
            raise UserError("--teacher and --oracle need --out DIR (where eval.json goes).")
        if teacher is not None and Path(teacher).is_dir():
            from llm4marl.datasets.store import Dataset

            env_id = Dataset.open(Path(teacher)).manifest["env"]["id"]
            temperature = teacher_temperature if teacher_temperature is not None or avoid_failures else 1.0
            results = ev.evaluate_teacher(env or env_id, Path(teacher), "labels", episodes, seed, teacher_id,
                                          avoid_failures=avoid_failures, temperature=temperature, **env_kwargs)
            meta = {"teacher": teacher}
        elif env is None:
            raise UserError(f"{teacher!r} is not a dataset directory; a control (uniform, oracle[-local][:P]) and "
                            f"--oracle need --env." if teacher else "--oracle needs --env.")
        elif teacher is not None:
            if avoid_failures:
                raise UserError("--avoid-failures reads a dataset's exploratory episodes: it goes with --teacher DATA.")
            results = ev.evaluate_teacher(env, None, teacher, episodes, seed,
                                          temperature=1.0 if teacher_temperature is None else teacher_temperature,
                                          **env_kwargs)
            meta = {"teacher": teacher}
        else:
            results = ev.evaluate_oracle(env, episodes, seed, **env_kwargs)
            meta = {"oracle": True}
        where = out / ev.EVAL_FILE
        ev.save_results(where, results, meta)
    table = Table(title=f"{results[0].label} on {results[0].env} ({episodes} episodes from seed {seed})",
                  box=None, header_style="bold")
    for col in ("mode", "success rate", "95 % interval", "mean return", "episode length"):
        table.add_column(col, justify="left" if col == "mode" else "right")
    for r in results:
        lo, hi = r.success_ci95
        table.add_row(r.mode, f"{r.success_rate:.3f}", f"[{lo:.3f}, {hi:.3f}]", f"{r.mean_return:.4f}",
                      f"{r.episode_length:.1f}")
    console.print(table)
    for r in results:
        if r.extra and r.extra.get("unlabelled_steps", 0) > 0:
            console.print(f"[dim]{r.mode}: {r.extra['unlabelled_steps']:.1%} of the steps met a situation the "
                          f"store has no label for; those acted uniformly over the admissible options.[/]")
    for r in results:
        if r.failed_seeds:
            shown = ", ".join(map(str, r.failed_seeds[:FAILED_SHOWN]))
            more = f" and {len(r.failed_seeds) - FAILED_SHOWN} more" if len(r.failed_seeds) > FAILED_SHOWN else ""
            console.print(f"[dim]{r.mode}: failed on the episodes of seed {shown}{more} (every one in "
                          f"{where.name}'s failed_seeds).[/]")
    console.print(f"wrote {where}")


@app.command(epilog="""Examples:

  llm4marl report runs/mappo-s* runs/llm-s* --out reports/rbd

  llm4marl report runs/*/ runs/teacher --out reports/all --title "RedBlueDoors-6x6, 500k steps"
""")
@_user_errors
def report(
    runs: Annotated[list[Path], typer.Argument(help="Run directories (training runs and eval-only directories).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Where report.md, report.json and the PNGs go.")],
    title: Annotated[str, typer.Option(help="The report's heading.")] = "llm4marl report",
) -> None:
    """Compare runs grouped by their config label: a markdown + JSON table and PNG learning curves."""
    from llm4marl.distill.report import cell
    from llm4marl.distill.report import report as make_report

    result = make_report(runs, out, title)
    shown = (("seeds", "seeds"), ("norm. AULC", "normalised_aulc"), ("steps to 90 %", "steps_to_90"),
             ("final train success", "final_success"),
             ("at the end", "end_success"), ("eval success", "eval_success_greedy"),
             ("eval return", "eval_return_greedy"))  # the rest is in report.md
    for env in dict.fromkeys(g["env"] for g in result.groups):
        table = Table(title=env, box=None, header_style="bold")
        table.add_column("run", no_wrap=True)
        for header, _ in shown:
            table.add_column(header, justify="right", overflow="fold")
        for g in (g for g in result.groups if g["env"] == env):
            table.add_row(g["label"], *(cell(g, k) for _, k in shown))
        console.print(table)
    console.print(f"wrote {out / 'report.md'}, {out / 'report.json'}"
                  + "".join(f", {p}" for p in result.pngs))


datasets_app = typer.Typer(
    help="Share datasets: verify | merge (and compact) | info | card.", no_args_is_help=True,
    rich_markup_mode="rich")
app.add_typer(datasets_app, name="datasets")


@datasets_app.command("verify", epilog="""Examples:

  llm4marl datasets verify data/rbd                  (after untarring a shared dataset, before using it)

  tar xzf rbd.tar.gz && llm4marl datasets verify rbd && llm4marl sql rbd
""")
@_user_errors
def datasets_verify(data: Annotated[Path, typer.Argument(help="Dataset directory.")]) -> None:
    """Check a dataset without changing it: every part listed, present, readable, of the format's
    schema and matching its sha256; no key twice; no link or odd file name. One line per problem,
    exit 1 if any."""
    from llm4marl.datasets.share import check

    result = check(data)
    for problem in result.problems:
        console.print(f"problem: {problem}", markup=False, highlight=False)
    if result.problems:
        raise typer.Exit(1)
    for note in result.notes:  # only on a clean dataset: a failing one shows its problems alone
        console.print(f"note: {note}", markup=False, highlight=False)
    console.print(f"OK: {data}: {result.summary}", markup=False, highlight=False)


@datasets_app.command("merge", epilog="""Examples:

  llm4marl datasets merge data/rbd-a data/rbd-b --out data/rbd          (two collections of one env)

  llm4marl datasets merge data/rbd --out data/rbd-compact               (one source: compact it)

  llm4marl datasets merge shard-*/ --out data/rbd --license cc-by-4.0
""")
@_user_errors
def datasets_merge(
    sources: Annotated[list[Path], typer.Argument(help="Dataset directories of one env (id and kwargs).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="A new (or empty) directory for the merged dataset.")],
    license: Annotated[str | None, typer.Option(help="The merged dataset's license id (default: the sources').")
                       ] = None,
    part_rows: Annotated[int, typer.Option(help="Rows per part at most.")] = 200_000,
) -> None:
    """Merge datasets of one env into a new directory, compacted: observations in as few parts as
    contiguous episodes allow, labels and transcripts in one part per teacher.

    Merging one source into a new directory is how a dataset is compacted (and given checksums).
    A key found twice is kept once if its contents agree, and is an error if not; a failed merge
    leaves nothing behind.
    """
    from llm4marl.datasets.merge import merge

    result = merge(sources, out, license=license, part_rows=part_rows)
    dups = (f"; kept once: {result.duplicate_episodes} episodes and {result.duplicate_labels} labels found twice"
            if result.duplicate_episodes or result.duplicate_labels else "")
    teachers = ", ".join(f"{t} {c['contexts']} contexts" for t, c in result.labels_per_teacher.items()) or "none"
    console.print(f"[green]merged[/] {len(result.sources)} datasets into {result.out}: {result.episodes} episodes in "
                  f"{result.parts['observations']} parts, {result.parts['labels']} label parts (teachers: "
                  f"{teachers}){dups}.", highlight=False)


@datasets_app.command("info", epilog="""Examples:

  llm4marl datasets info data/rbd
""")
@_user_errors
def datasets_info(data: Annotated[Path, typer.Argument(help="Dataset directory.")]) -> None:
    """What the dataset card says: env, runs and their commands, teachers, counts, license, size."""
    from llm4marl.datasets.share import human_size, info

    about = info(data)
    kwargs = json.dumps(about.env.get("kwargs") or {}, sort_keys=True)
    console.print(Text(f"{data}: {about.env.get('id')} {kwargs}, license {about.license}, schema version "
                       f"{about.schema_version}, created by {about.created}", style="bold"))
    console.print(Text("runs", style="bold"), Text("(none)" if not about.runs else ""))
    for r in about.runs:
        console.print(Text(f"  {r['run']}: {r['episodes']} episodes, from {r['created_at']}\n    {r['command']}"))
    console.print(Text("teachers", style="bold"), Text("(none: not labelled)" if not about.teachers else ""))
    for t in about.teachers:
        console.print(Text(f"  {t['teacher_id']}: {t['model']} (sha256 {str(t['model_sha256'])[:12]}…), template "
                           f"{t['prompt']} (sha256 {str(t['prompt_sha256'])[:12]}…), {t['mode']} mode, {t['rounds']} "
                           f"rounds, aggregate {t['aggregate']}: {t['contexts']} contexts ({t['invalid_contexts']} "
                           f"invalid), {t['llm_calls']} LLM calls\n    {t['command']}"))
    c = about.counts
    console.print(f"{c.get('episodes', 0)} episodes, {c.get('observation_rows', 0):,} observation rows, "
                  f"{c.get('labels_rows', 0):,} label rows, {c.get('transcripts_rows', 0):,} transcript rows; "
                  f"{sum(about.parts.values())} parts ({', '.join(f'{n} {t}' for t, n in about.parts.items())}), "
                  f"{human_size(about.bytes)} on disk.", highlight=False)


@datasets_app.command("card", epilog="""Examples:

  llm4marl datasets card data/rbd --license cc-by-4.0

  llm4marl datasets card data/rbd                       (rewrite README.md from the manifest)
""")
@_user_errors
def datasets_card(
    data: Annotated[Path, typer.Argument(help="Dataset directory.")],
    license: Annotated[str | None, typer.Option(help="Set the license id (mit, cc-by-4.0, other, ...).")] = None,
) -> None:
    """(Re)write a dataset's card, README.md, from its manifest; --license sets its license first."""
    from llm4marl.datasets.card import CARD
    from llm4marl.datasets.share import rewrite_card

    manifest = rewrite_card(data, license)
    console.print(f"wrote {data / CARD} (license {manifest.get('license', 'unknown')})", highlight=False)


def _cell(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list):
        return "[" + ", ".join(_cell(v) for v in value) + "]"
    return "" if value is None else str(value)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
