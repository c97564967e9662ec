"""The CLI hands off to the library and turns bad input into one clear line, exit code 2."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from llm4marl.cli import app
from llm4marl.envs import env_ids

runner = CliRunner()


def test_envs_lists_every_id_once():
    result = runner.invoke(app, ["envs"])
    assert result.exit_code == 0
    for env_id in env_ids():
        assert result.output.count(env_id) == 1


def test_collect_writes_a_dataset(tmp_path: Path):
    out = tmp_path / "d"
    result = runner.invoke(app, ["collect", "--env", "RedBlueDoors-6x6", "--episodes", "3", "--policy", "oracle",
                                 "--seed", "2", "--env-arg", "max_steps=100", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "wrote 3 episodes" in result.output and "run oracle-s2" in result.output
    assert (out / "manifest.json").is_file() and list((out / "observations").glob("part-*.parquet"))


def test_bad_input_is_one_clear_line(tmp_path: Path):
    cases = [
        (["collect", "--env", "Nope", "--out", str(tmp_path / "x")], "unknown env id 'Nope'"),
        (["collect", "--env", "RedBlueDoors-6x6", "--env-arg", "agents", "--out", str(tmp_path / "x")],
         "--env-arg takes KEY=VALUE"),
        (["collect", "--env", "RedBlueDoors-6x6", "--env-arg", "wings=2", "--out", str(tmp_path / "x")],
         "does not take wings"),
        (["collect", "--env", "RedBlueDoors-6x6", "--episodes", "0", "--out", str(tmp_path / "x")],
         "--episodes must be at least 1"),
    ]
    for args, message in cases:
        result = runner.invoke(app, args)
        assert result.exit_code == 2, (args, result.output)
        assert message in result.output and "Traceback" not in result.output


def test_help_has_examples():
    result = runner.invoke(app, ["collect", "--help"])
    assert result.exit_code == 0 and "Examples" in result.output


def test_label_and_sql_through_the_cli(tmp_path: Path):
    out = tmp_path / "d"
    collected = runner.invoke(app, ["collect", "--env", "SimpleDoorKey", "--episodes", "2", "--out", str(out)])
    assert collected.exit_code == 0
    result = runner.invoke(app, ["label", str(out), "--limit", "1", "--rounds", "1"])
    assert result.exit_code == 0, result.output
    assert "labelled 1 contexts with 1 LLM calls" in result.output
    again = runner.invoke(app, ["label", str(out), "--limit", "1", "--rounds", "1"])
    assert "labelled 0 contexts with 0 LLM calls" in again.output and "1 were already labelled" in again.output
    bad = runner.invoke(app, ["label", str(out), "--model", str(tmp_path / "none.gguf")])
    assert bad.exit_code == 2 and "does not exist" in bad.output and "Traceback" not in bad.output
    rows = runner.invoke(app, ["sql", str(out), "select count(*) as n from labels", "-f", "json"])
    assert rows.exit_code == 0 and '"n": 1' in rows.output


def test_train_through_the_cli(tmp_path: Path):
    config = tmp_path / "train.toml"
    config.write_text('num_envs = 2\nrollout_steps = 16\nepochs = 1\neval_every = 1\neval_episodes = 1\n')
    run = tmp_path / "run"
    result = runner.invoke(app, ["train", "--env", "RedBlueDoors-6x6", "--teacher", "uniform", "--total-steps", "32",
                                 "--config", str(config), "--out", str(run)])
    assert result.exit_code == 0, result.output
    assert "trained 1 iterations (32 env steps)" in result.output
    assert (run / "metrics.parquet").exists()
    more = runner.invoke(app, ["train", "--resume", str(run), "--total-steps", "64"])
    assert more.exit_code == 0 and "trained 2 iterations" in more.output
    bad = runner.invoke(app, ["train", "--env", "RedBlueDoors-6x6", "--teacher", "genius",
                              "--out", str(tmp_path / "b")])
    assert bad.exit_code == 2 and "unknown --teacher 'genius'" in bad.output
    for flags, want in ((["--adv-norm", "return"], "return"), (["--no-adv-norm"], "off")):  # (the old spelling)
        out = tmp_path / want
        ok = runner.invoke(app, ["train", "--env", "RedBlueDoors-6x6", "--teacher", "uniform", "--total-steps", "32",
                                 "--config", str(config), "--out", str(out), *flags])
        assert ok.exit_code == 0, ok.output
        assert json.loads((out / "config.json").read_text())["adv_norm"] == want
