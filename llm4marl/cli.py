"""The ``llm4marl`` command: parses, calls one library function per verb, prints.

    llm4marl envs
    llm4marl collect --env RedBlueDoors-6x6 --episodes 50 --policy skills --out data/rbd
"""

from __future__ import annotations

import functools
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from llm4marl.errors import UserError

app = typer.Typer(
    name="llm4marl",
    help="An LLM as a policy prior for multi-agent RL: collect | label | train | eval.",
    no_args_is_help=True,
    add_completion=False,
    rich_markup_mode="rich",
)
console = Console()
err_console = Console(stderr=True)
F = TypeVar("F", bound=Callable[..., Any])


def _user_errors(fn: F) -> F:
    """Print a :class:`UserError` as one clear line and exit 2, never a traceback."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except UserError as e:
            err_console.print(f"[bold red]error:[/] {e}", highlight=False)
            raise typer.Exit(2) from None

    return wrapper  # type: ignore[return-value]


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
) -> None:
    """Roll out exploratory policies and store every agent-step as Parquet (stage one).

    Rerunning the same command resumes it (stored episodes are skipped); another --seed or
    --policy appends a new run to the same dataset.
    """
    from llm4marl.pipeline.collect import CollectConfig
    from llm4marl.pipeline.collect import collect as run_collect

    config = CollectConfig(env=env, out=out, episodes=episodes, policy=policy, seed=seed,
                           env_kwargs=_parse_env_args(env_arg or []), option_steps=option_steps,
                           primitive_prob=primitive_prob)
    progress = Progress(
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


def main() -> None:
    app()


if __name__ == "__main__":
    main()
