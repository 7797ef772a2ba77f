"""Config files (JSON and YAML) read strictly, on ``td3-rl train --config`` and in Python,
and the resume rules that follow from the config's three groups."""

from __future__ import annotations

import dataclasses
import json

import pytest

from td3_rl.cli import main
from td3_rl.trainers.config import Hyperparameters, RunIdentity, RunSettings, TD3Config, read_config_file
from td3_rl.trainers.config_types import ConfigFileError
from td3_rl.trainers.resume import OVERRIDABLE_FIELDS, RUNTIME_FIELDS


@pytest.fixture
def fake_train(monkeypatch):
    calls: list[TD3Config] = []

    def train(config: TD3Config, **options) -> dict:
        calls.append(config)
        return {"final_eval_mean": 1.0, "run_dir": str(config.resolved_run_dir)}

    from td3_rl.trainers import training

    monkeypatch.setattr(training, "train", train)
    return calls


GOOD_YAML = """\
task: hopper
total_steps: 2e5      # YAML 1.1 reads 2e5 as text; td3_rl reads it as the number it is
hidden_sizes: [64, 64]
prioritized: true
tau: 0.01
"""


@pytest.mark.parametrize("suffix", [".json", ".yaml", ".yml"])
def test_a_good_file_gives_its_values_and_options_override_them(suffix, fake_train, tmp_path):
    path = tmp_path / f"cfg{suffix}"
    if suffix == ".json":
        path.write_text(json.dumps({"task": "hopper", "total_steps": 2e5, "hidden_sizes": [64, 64], "tau": 0.01}))
    else:
        path.write_text(GOOD_YAML)
    assert main(["train", "--config", str(path), "--tau", "0.02", "--run-dir", str(tmp_path / "run")]) == 0
    (cfg,) = fake_train
    assert (cfg.task, cfg.total_steps, cfg.hidden_sizes, cfg.tau) == ("hopper", 200_000, (64, 64), 0.02)
    assert cfg.init_random_steps == 1000  # the file names no start steps: hopper's recipe settings


@pytest.mark.parametrize(
    ("name", "text", "message"),
    [
        ("unknown.yaml", "task: hopper\nlearning_rate: 0.001\n", "unknown.yaml: unknown config fields: learning_rate"),
        ("type.yaml", "batch_size: 16.7\n", "type.yaml: batch_size must be an integer, got 16.7"),
        ("flag.yaml", "save_buffer: 'false'\n", "flag.yaml: save_buffer must be true or false, got 'false'"),
        ("widths.yml", "hidden_sizes: 64\n", "widths.yml: hidden_sizes must be a list of integers, got 64"),
        ("range.yaml", "tau: 2\n", "range.yaml: tau must lie in (0, 1], got 2"),
        ("syntax.yaml", "task: [hopper\n", "syntax.yaml is not valid YAML"),
        ("list.yaml", "- 1\n- 2\n", "list.yaml: a config must be a YAML mapping of fields, got a list"),
        ("type.json", '{"eval_every": "5000"}', "type.json: eval_every must be an integer, got '5000'"),
        ("syntax.json", '{"task": ', "syntax.json is not valid JSON"),
    ],
)
def test_a_bad_file_is_one_line_naming_it_exit_2(name, text, message, fake_train, tmp_path, capsys):
    (tmp_path / name).write_text(text)
    assert main(["train", "--config", str(tmp_path / name), "--run-dir", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and message in err, err
    assert not fake_train and not (tmp_path / "run").exists()


def test_a_recipe_takes_a_config_file(fake_train, tmp_path):
    from td3_rl.cli import run_recipe

    (tmp_path / "c.yaml").write_text("seed: 4\nbatch_size: 64\n")
    run_recipe(TD3Config(task="hopper", init_random_steps=1000), ["--config", str(tmp_path / "c.yaml"), "--seed", "5"])
    assert (fake_train[-1].seed, fake_train[-1].batch_size) == (5, 64)


@pytest.fixture
def file_reads(monkeypatch):
    """The paths ``--config`` read, one entry per read of a file."""
    from td3_rl.cli import options

    reads: list[str] = []

    def read(path):
        reads.append(str(path))
        return read_config_file(path)

    monkeypatch.setattr(options, "read_config_file", read)
    return reads


def test_each_route_reads_the_file_once(fake_train, file_reads, tmp_path, capsys):
    from td3_rl.cli import build_parser, run_recipe
    from td3_rl.cli.sweep_command import sweep_and_scheduler

    path = tmp_path / "c.yaml"
    path.write_text("task: hopper\ntau: 0.01\n")
    assert main(["train", "--config", str(path), "--run-dir", str(tmp_path / "run")]) == 0
    run_recipe(TD3Config(task="hopper"), ["--config", str(path), "--run-dir", str(tmp_path / "recipe")])
    sweep_and_scheduler(build_parser().parse_args(["sweep", "--task", "hopper", "--seeds", "0", "--config", str(path)]))
    (tmp_path / "old").mkdir()
    TD3Config(task="hopper").save(tmp_path / "old" / "config.json")
    assert main(["train", "--config", str(path), "--resume", "--run-dir", str(tmp_path / "old")]) == 2
    assert "--config and --resume clash" in capsys.readouterr().err
    assert file_reads == [str(path)] * 4


@pytest.mark.parametrize("suffix", [".json", ".yaml"])
def test_save_and_load_round_trip(suffix, tmp_path):
    cfg = TD3Config(task="ant", hidden_sizes=(32, 16), lr_actor=3e-4, tau=1e-05, logger_name="a b")
    cfg.save(tmp_path / f"c{suffix}")
    assert TD3Config.load(tmp_path / f"c{suffix}") == cfg


def test_python_values_are_not_coerced():
    with pytest.raises(ValueError, match=r"total_steps must be an integer, got 1000000\.0"):
        TD3Config(total_steps=1e6).validate()
    with pytest.raises(ValueError, match="lr_actor must be a number, got True"):
        TD3Config(lr_actor=True).validate()
    with pytest.raises(ConfigFileError, match="my.json: seed must be an integer, got '3'"):
        TD3Config.from_dict({"seed": "3"}, source="my.json")


def test_the_resume_rules_follow_from_the_groups():
    names = [f.name for f in dataclasses.fields(TD3Config)]
    groups = [[f.name for f in dataclasses.fields(g)] for g in (RunIdentity, Hyperparameters, RunSettings)]
    assert sorted(names) == sorted(sum(groups, []))
    assert RUNTIME_FIELDS == tuple(groups[2]) and OVERRIDABLE_FIELDS == tuple(groups[1])
    assert set(groups[0]) == {
        "task",
        "seed",
        "hidden_sizes",
        "num_critics",
        "buffer_size",
        "buffer_storage",
        "prioritized",
        "priority_alpha",
        "num_envs",
        "batched_env",
        "collector",
    }
    assert set(RUNTIME_FIELDS) == {
        "resume",
        "total_steps",
        "progress",
        "run_dir",
        "flush_denormal",
        "manual_grads",
        "threads",
        "device",
        "eval_every",
        "eval_episodes",
        "logger",
        "logger_project",
        "logger_name",
        "checkpoint_every",
        "save_buffer",
        "video",
    }


def test_a_resumed_runs_config_json_starts_new_runs_and_sweeps(fake_train, tmp_path, monkeypatch):
    saved = TD3Config(task="Pendulum-v1", seed=3, run_dir=str(tmp_path / "old"), resume=True, tau=0.01)
    path = tmp_path / "config.json"
    saved.save(path)
    assert main(["train", "--config", str(path), "--run-dir", str(tmp_path / "new"), "--no-progress"]) == 0
    (config,) = fake_train
    assert (config.resume, config.seed, config.tau) == (False, 3, 0.01)  # a file never asks to resume

    from td3_rl.cli import pool

    jobs = []
    monkeypatch.setattr(pool, "run_jobs", lambda todo, *a, **k: jobs.extend(todo) or {j.name: 0 for j in todo})
    argv = ["sweep", "--task", "Pendulum-v1", "--seeds", "0", "1", "--config", str(path)]
    assert main([*argv, "--sweep-dir", str(tmp_path / "sweep")]) in (0, 1)
    assert [j.name for j in jobs] == ["seed 0", "seed 1"]  # the sweep's seeds and folders, not the file's
    assert all("--tau" in j.argv and str(tmp_path / "old") not in " ".join(j.argv) for j in jobs)


def test_yaml_numbers_read_as_yaml_1_2_does(tmp_path):
    path = tmp_path / "numbers.yaml"
    path.write_text("total_steps: 1.5e5\nlr_critic: 1.5E-4\nseed: 010\nbatch_size: 1_000\neval_every: 0x10\n")
    data = read_config_file(path)
    assert data == {"total_steps": 150000.0, "lr_critic": 1.5e-4, "seed": 10, "batch_size": 1000, "eval_every": 16}
    config = TD3Config.load(path)
    assert (config.total_steps, config.seed) == (150_000, 10)
