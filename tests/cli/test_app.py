"""The td3-rl command and the recipes' command line, with training and checkpoints faked."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import runpy
import sys
from pathlib import Path

import pytest
import torch
from tensordict.nn import TensorDictModule

from td3_rl.cli import add_config_arguments, build_parser, config_from_args, main, run_recipe
from td3_rl.envs.tasks import TASKS
from td3_rl.trainers.config import TD3Config

RECIPES = sorted((Path(__file__).parents[2] / "recipes").glob("td3_*.py"))


@pytest.fixture
def fake_train(monkeypatch):
    """Replace td3_rl.trainers.training.train with one that records the config it gets."""
    calls: list[TD3Config] = []

    def train(config: TD3Config, **options) -> dict:
        calls.append(config)
        return {"final_eval_mean": 12.5, "run_dir": str(config.resolved_run_dir)}

    from td3_rl.trainers import training

    monkeypatch.setattr(training, "train", train)
    return calls


@pytest.fixture
def fake_checkpoint(monkeypatch):
    """load_policy: a zero-action policy for inverted_pendulum, or FileNotFoundError like the real one."""

    from td3_rl.trainers import policy

    def load_policy(run_dir, which="latest", device="cpu"):
        run_dir = Path(run_dir)
        if not run_dir.is_dir():
            raise FileNotFoundError(f"run folder not found: {run_dir}")
        if not (run_dir / "checkpoints").is_dir():
            raise FileNotFoundError(f"no checkpoints in {run_dir}")
        zero = TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 1), ["observation"], ["action"])
        config = TD3Config(task="inverted_pendulum", seed=1)
        return policy.Policy(zero, config, obs_dim=5, action_low=-torch.ones(1), action_high=torch.ones(1))

    monkeypatch.setattr(policy, "load_policy", load_policy)


def _help_of(defaults: TD3Config) -> str:
    parser = argparse.ArgumentParser(
        prog="x", formatter_class=lambda prog: argparse.HelpFormatter(prog, width=10_000, max_help_position=200)
    )
    add_config_arguments(parser, defaults)
    return parser.format_help()


def test_every_field_is_an_option_with_its_help_and_default():
    text = _help_of(TD3Config(task="hopper", init_random_steps=1000))
    for f in dataclasses.fields(TD3Config):
        flag = "--" + f.name.replace("_", "-")
        line = next(line for line in text.splitlines() if line.strip().startswith(flag))
        assert f.metadata["help"][:30] in line, flag
        assert "(default: " in line, flag
    assert "(default: hopper)" in text and "(default: 1000)" in text
    assert "(default: 400 300)" in text and "--no-progress" in text and "{memory,memmap}" in text


def test_options_parse_to_typed_config_fields_and_only_given_ones_change():
    parser = argparse.ArgumentParser()
    add_config_arguments(parser, TD3Config())
    base = TD3Config(task="ant", lr_actor=3e-4)
    ns = parser.parse_args(
        "--seed 3 --total-steps 2e5 --hidden-sizes 256 256 --tau 0.01 --prioritized --no-progress "
        "--buffer-storage memmap --updates-per-step 0.5".split()
    )
    cfg = config_from_args(ns, base)
    assert cfg == base.replace(
        seed=3,
        total_steps=200_000,
        hidden_sizes=(256, 256),
        tau=0.01,
        prioritized=True,
        progress=False,
        buffer_storage="memmap",
        updates_per_step=0.5,
    )
    assert isinstance(cfg.total_steps, int) and isinstance(cfg.hidden_sizes, tuple)
    assert config_from_args(parser.parse_args([]), base) == base


@pytest.mark.parametrize("argv", [["--logger", "mlflow"], ["--total-steps", "1.5"], ["--gamma", "high"]])
def test_malformed_options_exit_2(argv, capsys):
    parser = argparse.ArgumentParser()
    add_config_arguments(parser, TD3Config())
    with pytest.raises(SystemExit) as exc:
        parser.parse_args(argv)
    assert exc.value.code == 2 and "error" in capsys.readouterr().err


def test_train_builds_the_config_and_calls_train(fake_train, capsys):
    assert main(["train", "--task", "hopper", "--total-steps", "2000", "--seed", "2"]) == 0
    (cfg,) = fake_train
    assert (cfg.task, cfg.total_steps, cfg.seed, cfg.batch_size) == ("hopper", 2000, 2, 100)
    assert "final evaluation return 12.5" in capsys.readouterr().out


def test_train_starts_from_a_saved_config(fake_train, tmp_path):
    TD3Config(task="reacher", batch_size=64).save(tmp_path / "config.json")
    assert main(["train", "--config", str(tmp_path / "config.json"), "--seed", "5"]) == 0
    assert (fake_train[0].task, fake_train[0].batch_size, fake_train[0].seed) == ("reacher", 64, 5)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["train", "--tau", "1.5"], "tau must lie in (0, 1], got 1.5"),
        (["train", "--task", "cheetah"], "unknown task 'cheetah'"),
        (["train", "--task", "CartPole-v1"], "TD3 needs a continuous Box"),
        (["train", "--config", "/no/such/config.json"], "config file /no/such/config.json does not exist"),
        (["eval", "/no/such/run"], "run folder not found"),
        (["plot", "/no/such/run"], "run folder not found"),
    ],
)
def test_user_mistakes_are_one_line_errors_with_exit_code_2(argv, message, fake_train, fake_checkpoint, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not fake_train


def test_eval_without_checkpoints_is_a_one_line_error(fake_checkpoint, tmp_path, capsys):
    assert main(["eval", str(tmp_path)]) == 2
    assert capsys.readouterr().err.strip() == f"td3-rl eval: error: no checkpoints in {tmp_path}"


def test_eval_prints_mean_and_std_and_writes_a_video(fake_checkpoint, tmp_path, capsys):
    (tmp_path / "checkpoints").mkdir()
    video = tmp_path / "out.mp4"
    assert main(["eval", str(tmp_path), "--episodes", "2", "--video", str(video)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("inverted_pendulum: ") and " ± " in out and "over 2 episodes (seed 10001)" in out
    assert video.stat().st_size > 0


def test_plot_writes_the_png(tmp_path, capsys):
    run = tmp_path / "hopper" / "seed0"
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"task": "hopper"}))
    (run / "evaluations.csv").write_text("step,mean_return,std_return\n5000,1.0,0.1\n10000,2.0,0.1\n")
    out = tmp_path / "curves.png"
    assert main(["plot", str(tmp_path), "-o", str(out)]) == 0
    assert out.read_bytes()[:4] == b"\x89PNG" and f"wrote {out}" in capsys.readouterr().out


def test_plot_names_the_file_it_wrote_when_the_name_has_no_suffix(tmp_path, capsys):
    run = tmp_path / "runs" / "seed0"
    run.mkdir(parents=True)
    (run / "evaluations.csv").write_text("step,mean_return,std_return\n5000,1.0,0.1\n10000,2.0,0.1\n")
    assert main(["plot", str(run), "-o", str(tmp_path / "curves")]) == 0
    png = tmp_path / "curves.png"
    assert png.read_bytes()[:4] == b"\x89PNG" and f"wrote {png}\n" == capsys.readouterr().out


def test_run_recipe_takes_the_run_options_of_train(monkeypatch, capsys):
    from td3_rl.trainers import training

    calls: list[dict] = []
    monkeypatch.setattr(training, "train", lambda config, **options: calls.append(options) or {})
    recipe = TD3Config(task="hopper", init_random_steps=1000)
    run_recipe(recipe, ["--overwrite"])
    assert calls[-1]["overwrite"] is True and calls[-1]["checkpoint"] is None
    with pytest.raises(SystemExit) as exc:
        run_recipe(recipe, ["--from", "5"])
    assert (
        exc.value.code == 2
        and "--from names the checkpoint to resume from: it needs --resume" in capsys.readouterr().err
    )


def test_subcommands_are_registered():
    choices = build_parser()._subparsers._group_actions[0].choices  # type: ignore[union-attr]
    assert {"train", "eval", "plot"} <= set(choices)


def test_run_recipe_applies_overrides_and_rejects_bad_values(fake_train, capsys):
    recipe = TD3Config(task="hopper", init_random_steps=1000)
    run_recipe(recipe, ["--total-steps", "200000", "--seed", "3"])
    assert fake_train[-1] == recipe.replace(total_steps=200_000, seed=3)
    with pytest.raises(SystemExit) as exc:
        run_recipe(recipe, ["--batch-size", "0"])
    assert exc.value.code == 2 and "batch_size must be >= 1" in capsys.readouterr().err


def test_there_is_one_recipe_per_task():
    assert {p.stem.removeprefix("td3_") for p in RECIPES} == set(TASKS)


@pytest.mark.parametrize("path", RECIPES, ids=lambda p: p.stem)
def test_recipes_hold_paper_settings_and_run_their_command_line(path, fake_train, monkeypatch):
    cfg: TD3Config = runpy.run_path(str(path))["CONFIG"]
    cfg.validate()
    assert cfg.task == path.stem.removeprefix("td3_")
    assert cfg.init_random_steps == TASKS[cfg.task].init_random_steps
    paper = dict(
        hidden_sizes=(400, 300),
        lr_actor=1e-3,
        lr_critic=1e-3,
        batch_size=100,
        gamma=0.99,
        tau=0.005,
        policy_noise=0.2,
        noise_clip=0.5,
        policy_delay=2,
        exploration_noise=0.1,
        num_critics=2,
        total_steps=1_000_000,
        eval_every=5_000,
        eval_episodes=10,
    )
    assert {k: getattr(cfg, k) for k in paper} == paper
    monkeypatch.setattr(sys, "argv", [str(path), "--seed", "4", "--total-steps", "2e4"])
    runpy.run_path(str(path), run_name="__main__")
    assert fake_train[-1] == cfg.replace(seed=4, total_steps=20_000)


def test_help_of_td3config_gives_every_field_its_meaning_and_default():
    """help(TD3Config) explains each field with the text --help prints, not one line."""
    import pydoc

    page = pydoc.render_doc(TD3Config, renderer=pydoc.plaintext)
    text = " ".join(word for word in page.split() if word != "|")  # pydoc's margin of a class page
    assert "Attributes:" in text
    for f in dataclasses.fields(TD3Config):
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        meaning = " ".join(f.metadata["help"].split())
        assert f"{f.name}: {meaning} Default: {default!r}." in text, f.name


def test_recipe_help_lists_every_option(capsys):
    with pytest.raises(SystemExit) as exc:
        run_recipe(TD3Config(task="ant"), ["--help"], description="TD3 on Ant.")
    text = " ".join(capsys.readouterr().out.split())  # undo line wrapping
    assert exc.value.code == 0 and text.count("(default: ") >= len(dataclasses.fields(TD3Config))
    assert "TD3 on Ant." in text


def test_real_checkpoint_errors_are_one_line(tmp_path, capsys):
    assert main(["eval", str(tmp_path / "missing")]) == 2
    assert main(["eval", str(tmp_path)]) == 2
    first, second = capsys.readouterr().err.strip().splitlines()
    assert first == f"td3-rl eval: error: run folder {tmp_path / 'missing'} does not exist"
    assert second.startswith(f"td3-rl eval: error: run folder {tmp_path} holds no checkpoint")


def test_train_eval_plot_resume_end_to_end(tmp_path, capsys):
    run = tmp_path / "ip"
    tiny = [
        "--task",
        "inverted_pendulum",
        "--init-random-steps",
        "100",
        "--eval-every",
        "100",
        "--eval-episodes",
        "1",
        "--hidden-sizes",
        "16",
        "16",
        "--batch-size",
        "16",
        "--frames-per-batch",
        "20",
        "--no-progress",
        "--run-dir",
        str(run),
    ]
    assert main(["train", "--total-steps", "200", *tiny]) == 0
    assert (run / "config.json").is_file() and (run / "evaluations.csv").is_file()
    assert main(["train", "--total-steps", "200", *tiny]) == 2  # the folder already holds a run
    assert "already holds a run" in capsys.readouterr().err
    # --resume starts from the saved config: only the new budget needs giving
    assert main(["train", "--run-dir", str(run), "--resume", "--total-steps", "300", "--no-progress"]) == 0
    assert main(["eval", str(run), "--episodes", "1"]) == 0
    assert main(["plot", str(tmp_path), "-o", str(tmp_path / "c.png")]) == 0
    out = capsys.readouterr().out
    assert "inverted_pendulum: " in out and "over 1 episodes" in out
    from td3_rl.cli.results import load_curve

    assert load_curve(run).steps.tolist() == [100, 200, 300]


def test_readme_loop_example_runs_when_shortened():
    readme = (Path(__file__).parents[2] / "README.md").read_text()
    code = readme.split("## Compose the loss")[1].split("```python\n")[1].split("```")[0]
    line = "total_steps, start_steps, batch_size = 100_000, 1_000, 100"
    assert line in code
    scope: dict = {}
    exec(compile(code.replace(line, "total_steps, start_steps, batch_size = 60, 30, 8"), "README.md", "exec"), scope)
    assert scope["targets"].num_updates == 15  # steps 30, 32, ..., 58: the delayed cadence
    assert scope["actor"] is scope["explore"][0]
    assert (
        next(scope["actor"].parameters()).data_ptr()
        == next(iter(scope["loss"].actor_network_params.values(True, True))).data_ptr()
    )


@pytest.mark.parametrize("task", ["hopper", "halfcheetah"])
def test_train_starts_from_the_tasks_recipe_settings(task, fake_train, tmp_path):
    assert main(["train", "--task", task, "--run-dir", str(tmp_path / task)]) == 0
    assert fake_train[-1].init_random_steps == TASKS[task].init_random_steps  # 1e3 / 1e4, as the recipes
    assert main(["train", "--task", task, "--init-random-steps", "7", "--run-dir", str(tmp_path / "x")]) == 0
    assert fake_train[-1].init_random_steps == 7  # an explicit option still wins


def test_plot_by_sweep_draws_one_panel_per_sweep_folder(tmp_path, monkeypatch):
    import td3_rl.cli.results as results

    for sweep in ("ip-none", "ip-no_cdq"):
        run = tmp_path / sweep / "seed0"
        run.mkdir(parents=True)
        (tmp_path / sweep / "sweep.json").write_text("{}")
        (run / "config.json").write_text(json.dumps({"task": "inverted_pendulum"}))
        (run / "evaluations.csv").write_text("step,mean_return,std_return\n5000,1.0,0.1\n")
    groups: dict = {}
    real = results.load_curves
    monkeypatch.setattr(results, "load_curves", lambda dirs, key: groups.update(real(dirs, key)) or groups)
    assert (
        main(
            [
                "plot",
                str(tmp_path / "ip-none"),
                str(tmp_path / "ip-no_cdq"),
                "--by",
                "sweep",
                "-o",
                str(tmp_path / "c.png"),
            ]
        )
        == 0
    )
    assert list(groups) == ["ip-none", "ip-no_cdq"]  # by task, both would share one panel


def test_the_command_line_drops_torchrls_info_lines_unless_the_user_sets_the_level(monkeypatch):
    import logging

    torchrl_logger = logging.getLogger("torchrl")
    monkeypatch.setattr(torchrl_logger, "level", logging.INFO)
    monkeypatch.delenv("RL_LOGGING_LEVEL", raising=False)
    main(["plot", "/no/such/run"])
    assert os.environ["RL_LOGGING_LEVEL"] == "WARNING" and torchrl_logger.level == logging.WARNING
    monkeypatch.setenv("RL_LOGGING_LEVEL", "DEBUG")
    torchrl_logger.setLevel(logging.DEBUG)
    main(["plot", "/no/such/run"])
    assert torchrl_logger.level == logging.DEBUG


def test_ctrl_c_while_the_command_loads_ends_in_one_line_and_exit_130(monkeypatch, capsys):
    import importlib.abc

    from td3_rl.cli import entry

    class InterruptedLoad(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name == "td3_rl.cli.app":
                raise KeyboardInterrupt
            return None

    monkeypatch.delitem(sys.modules, "td3_rl.cli.app")
    monkeypatch.setattr(sys, "meta_path", [InterruptedLoad(), *sys.meta_path])
    assert entry.main() == 130
    assert capsys.readouterr().err == "td3-rl: interrupted while starting; nothing was written\n"
