"""Every bad input to ``td3-rl``: one line on stderr, exit code 2, before any work, data untouched.

Each case runs ``main([...])`` in this process with the training env, the networks,
evaluation and the sweep pool replaced by tripwires, so a case that got past the
checks fails loudly instead of training. After each case the saved run folder is
compared byte for byte, and the working folder (the default ``runs/`` lands there)
must still be empty.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from td3_rl.cli import main
from td3_rl.trainers import checkpoint as ck

NEW = "{tmp}/cwd/new-run"  # where a fresh run would go: it must never appear
TRAIN = ["train", "--task", "Pendulum-v1", "--run-dir", NEW, "--no-progress"]
RESUME = ["train", "--run-dir", "{saved}", "--resume", "--no-progress"]
SWEEP = ["sweep", "--task", "Pendulum-v1", "--seeds", "0", "--sweep-dir", "{tmp}/cwd/new-sweep"]
EVAL = ["eval", "{saved}"]

# (id, argv, a piece of the expected message)
CASES: list[tuple[str, list[str], str]] = []


def case(name: str, argv: list[str], message: str) -> None:
    CASES.append((name, argv, message))


# --- every numeric option: negative, zero, NaN, inf, huge, wrong type ------------------
INT_OPTIONS = {
    "--total-steps",
    "--init-random-steps",
    "--frames-per-batch",
    "--num-critics",
    "--batch-size",
    "--buffer-size",
    "--policy-delay",
    "--eval-every",
    "--eval-episodes",
    "--checkpoint-every",
    "--threads",
    "--seed",
}
SPECIAL = {  # values refused by another field's rule
    ("--num-critics", "1e9"): "need at least",
    ("--batch-size", "1e9"): "buffer_size must be >= batch_size",
    ("--batch-size", "2000000"): "buffer_size must be >= batch_size",
    ("--buffer-size", "50"): "buffer_size must be >= batch_size",
    ("--buffer-size", "1e15"): "needs at least",
    ("--updates-per-step", "0.001"): "rounds to 0 updates per batch",
}
for opt, values in {
    "--total-steps": ["-1", "0", "nan", "inf", "1e16", "abc", "1.5"],
    "--init-random-steps": ["-1", "nan", "1e16", "x"],
    "--frames-per-batch": ["0", "-5", "1e16", "2.5"],
    "--updates-per-step": ["0", "-1", "nan", "inf", "0.001", "x"],
    "--num-critics": ["0", "-1", "1e9", "two"],
    "--lr-actor": ["0", "-1", "nan", "inf", "fast"],
    "--lr-critic": ["0", "-0.001", "nan", "inf"],
    "--batch-size": ["0", "-1", "2000000", "1e9"],
    "--buffer-size": ["0", "-1", "1e15", "50"],
    "--gamma": ["-0.1", "1.5", "nan", "inf"],
    "--tau": ["0", "-0.1", "1.5", "nan", "inf"],
    "--policy-delay": ["0", "-1", "1.5"],
    "--policy-noise": ["-0.1", "nan", "inf"],
    "--noise-clip": ["-1", "nan", "inf"],
    "--exploration-noise": ["-0.1", "nan", "inf"],
    "--priority-alpha": ["-1", "nan", "inf"],
    "--priority-beta": ["-1", "nan", "inf"],
    "--eval-every": ["-1", "1e16", "x"],
    "--eval-episodes": ["0", "-1", "1e16"],
    "--checkpoint-every": ["-5", "1e16"],
    "--threads": ["-1", "1e6"],
    "--seed": ["-1", "1e30", "4294967296", "1.5", "abc"],
}.items():
    field = opt[2:].replace("-", "_")
    is_int = opt in INT_OPTIONS
    for value in values:
        not_a_number = value in ("abc", "x", "two", "fast")
        not_an_int = is_int and (value in ("nan", "inf") or value.endswith(".5"))
        message = "invalid" if not_a_number or not_an_int else SPECIAL.get((opt, value), field)
        case(f"{opt}={value}", [*TRAIN, opt, value], message)
for widths, message in [
    (["0"], "hidden_sizes must be one or more positive widths"),
    (["-1"], "hidden_sizes must be one or more positive widths"),
    (["64", "0"], "hidden_sizes must be one or more positive widths"),
    (["1e6", "1e6"], "need at least"),
    (["64", "x"], "invalid int value"),
    (["1.5"], "invalid int value"),
    ([], "expected at least one argument"),
]:
    case(f"--hidden-sizes {' '.join(widths) or '(none)'}", [*TRAIN, "--hidden-sizes", *widths], message)

# --- choices, devices, flags, unknown options ----------------------------------------------
for opt, value, message in [
    ("--logger", "mlflow", "invalid choice"),
    ("--buffer-storage", "disk", "invalid choice"),
    ("--matmul-dtype", "float16", "invalid choice"),
    ("--collector", "fast", "invalid choice"),
    ("--task", "NoSuchTask-v0", "unknown task"),
    ("--task", "Hoper", "unknown task 'Hoper' (did you mean 'hopper'?)"),
    ("--task", "", "task must be a non-empty task name"),
    ("--device", "banana", "device must be cpu, cuda, cuda:N or mps"),
    ("--device", "", "device must be cpu, cuda, cuda:N or mps"),
    ("--device", "meta", "device must be cpu, cuda, cuda:N or mps"),
    ("--device", "cuda:99", "cuda:99"),
]:
    case(f"{opt}={value or '(empty)'}", [*TRAIN, opt, value], message)
if not torch.cuda.is_available():
    case("--device=cuda without a GPU", [*TRAIN, "--device", "cuda"], "no usable CUDA GPU")
case("--save-buffer=false", [*TRAIN, "--save-buffer=false"], "ignored explicit argument")
case("unknown option", [*TRAIN, "--learning-rate", "1e-3"], "unrecognized arguments")
case("no subcommand", [], "the following arguments are required")
case("unknown subcommand", ["fly"], "invalid choice")

# --- run folders -------------------------------------------------------------------------
case("run dir is a file", ["train", "--task", "Pendulum-v1", "--run-dir", "{file}"], "is a file, not a folder")
case("run dir under a file", ["train", "--task", "Pendulum-v1", "--run-dir", "{file}/run"], "is a file, not a folder")
case("fresh run into a saved run", ["train", "--task", "Pendulum-v1", "--run-dir", "{saved}"], "already holds a run")
case("resume of nothing", ["train", "--run-dir", NEW, "--resume"], "cannot resume")
case("resume of a file", ["train", "--run-dir", "{file}", "--resume"], "is a file, not a folder")
case("locked run folder", [*RESUME, "--total-steps", "400"], "is in use by")  # the test holds the lock

# --- options that clash; resume changes ----------------------------------------------------
case("--overwrite with --resume", [*RESUME, "--overwrite"], "--overwrite and --resume clash")
case("--from without --resume", [*TRAIN, "--from", "step_100"], "needs --resume")
case(
    "--override without --resume", [*TRAIN, "--override", "lr_critic=1e-4"], "--override changes a setting on --resume"
)
case("--config with --resume", [*RESUME, "--config", "{cfg_good}"], "--config and --resume clash")
case("--override of no field", [*RESUME, "--override", "learning_rate=1"], "is not a config field")
case("--override of a fixed field", [*RESUME, "--override", "hidden_sizes=64"], "cannot change on resume")
case("--override of the task", [*RESUME, "--override", "task=hopper"], "cannot change on resume")
case("--override with a bad value", [*RESUME, "--override", "lr_critic=abc"], "lr_critic must be a number")
case("--override float for int", [*RESUME, "--override", "batch_size=16.7"], "batch_size must be an integer")
case("--override bad flag", [*RESUME, "--override", "save_buffer=maybe"], "save_buffer must be true or false")
case(
    "option and --override disagree",
    [*RESUME, "--lr-critic", "1e-4", "--override", "lr_critic=3e-4"],
    "given twice",
)
case("resume with another lr", [*RESUME, "--lr-actor", "3e-4"], "--override lr_actor=VALUE")
case("resume with other widths", [*RESUME, "--hidden-sizes", "64", "64"], "hidden_sizes cannot change on resume")
case("resume with another seed", [*RESUME, "--seed", "5"], "seed cannot change on resume")
case("resume from an unknown checkpoint", [*RESUME, "--from", "step_999"], "has no checkpoint 'step_999'")
case("resume from garbage", [*RESUME, "--from", "banana"], "has no checkpoint 'banana'")
case("resume with a bad value", [*RESUME, "--tau", "2"], "tau must lie in (0, 1]")

# --- config files ------------------------------------------------------------------------
for name, message in [
    ("cfg_garbage", "is not valid JSON"),
    ("cfg_list", "must be a JSON object of fields, got a list"),
    ("cfg_widths_string", "hidden_sizes must be a list of integers, got '64'"),
    ("cfg_flag_string", "save_buffer must be true or false, got 'false'"),
    ("cfg_float_int", "batch_size must be an integer, got 16.7"),
    ("cfg_float_int2", "eval_every must be an integer, got 250.5"),
    ("cfg_unknown", "unknown config fields: learning_rate"),
    ("cfg_negative_seed", "seed must lie in"),
    ("cfg_nan_tau", "tau must be a finite number"),
    ("cfg_bool_for_int", "total_steps must be an integer, got True"),
    ("cfg_dir", "is a folder, not a config file"),
    ("cfg_missing", "does not exist"),
]:
    case(name, ["train", "--config", "{" + name + "}", "--run-dir", NEW], message)

# --- eval ----------------------------------------------------------------------------------
for argv, message in [
    ([*EVAL, "--episodes", "0"], "--episodes must lie in"),
    ([*EVAL, "--episodes", "-1"], "--episodes must lie in"),
    ([*EVAL, "--episodes", "1e16"], "--episodes must lie in"),
    ([*EVAL, "--episodes", "x"], "invalid int value"),
    ([*EVAL, "--seed", "-1"], "--seed must lie in"),
    ([*EVAL, "--seed", "1e30"], "--seed must lie in"),
    ([*EVAL, "--device", "banana"], "--device must be cpu"),
    ([*EVAL, "--video", "{tmp}/cwd/out.avi"], "must name an .mp4 file"),
    ([*EVAL, "--video", "{file}/v.mp4"], "is a file, not a folder"),
    (["eval", "{tmp}/cwd/no-run"], "does not exist"),
    (["eval", "{file}"], "is a file, not a folder"),
    (["eval"], "the following arguments are required"),
]:
    case("eval " + " ".join(argv[2:] or argv[1:]), argv, message)

# --- sweeps, tables, plots -----------------------------------------------------------------
for argv, message in [
    ([*SWEEP, "--workers", "0"], "--workers must be >= 1"),
    ([*SWEEP, "--workers", "-1"], "--workers must be >= 1"),
    ([*SWEEP, "--progress-every", "0"], "--progress-every must be a positive number"),
    ([*SWEEP, "--progress-every", "nan"], "--progress-every must be a positive number"),
    ([*SWEEP, "--progress-every", "-3"], "--progress-every must be a positive number"),
    ([*SWEEP, "--seeds", "-1"], "seed must lie in"),
    ([*SWEEP, "--seeds", "1e30"], "seed must lie in"),
    ([*SWEEP, "--seeds", "0", "0"], "seeds repeat"),
    ([*SWEEP, "--ablation", "nope"], "invalid choice"),
    ([*SWEEP, "--seed", "3"], "a sweep sets seed itself"),
    ([*SWEEP, "--hidden-sizes", "0"], "hidden_sizes must be one or more positive widths"),
    ([*SWEEP, "--tau", "inf"], "tau must be a finite number"),
    (["sweep", "--seeds", "0"], "the following arguments are required: --task"),
    (["sweep", "--task", "NoSuchTask-v0", "--seeds", "0"], "unknown task"),
    (["train", "--task", "hoper", "--total-steps", "1000", "--run-dir", NEW], "did you mean 'hopper'?"),
    ([*SWEEP[:-1], "{file}"], "is a file, not a folder"),
    ([*SWEEP[:-1], "{file}/sweep"], "cannot create sweep folder"),
    (["table", "{saved}", "--last", "0"], "--last must lie in"),
    (["table", "{saved}", "--digits", "-1"], "--digits must lie in"),
    (["table", "{saved}", "--reach", "100"], "--reach needs --per-seed"),
    (["table", "{saved}", "--per-seed", "--reach", "nan"], "--reach needs --per-seed and a finite"),
    (["table", "{tmp}/cwd/nothing"], "not found"),
    (["plot", "{tmp}/cwd/nothing"], "not found"),
    (["plot", "{saved}", "-o", "{file}/curves.png"], "--output's folder"),
    (["plot", "{saved}", "-o", "{tmp}"], "is a folder, not a file"),
    (["plot", "{saved}", "--by", "tsak"], "cannot group runs by 'tsak': not a config field (did you mean 'task'?)"),
    (["table", "{saved}", "--group-by", "nosuchfield"], "cannot group runs by 'nosuchfield'"),
    (["export", "{saved}", "-o", "{file}/actor.pt2"], "--output's folder"),
    ([*TRAIN, "--bogus", "3"], "td3-rl train: error: unrecognized arguments: --bogus 3"),
    ([*EVAL, "--bogus"], "td3-rl eval: error: unrecognized arguments: --bogus"),
]:
    case(" ".join(argv).replace(" ".join(SWEEP[1:]), "SWEEP"), argv, message)


# --------------------------------------------------------------------------- the folders
CONFIG_FILES = {
    "cfg_good": {"task": "Pendulum-v1"},
    "cfg_list": [1, 2],
    "cfg_widths_string": {"task": "Pendulum-v1", "hidden_sizes": "64"},
    "cfg_flag_string": {"task": "Pendulum-v1", "save_buffer": "false"},
    "cfg_float_int": {"task": "Pendulum-v1", "batch_size": 16.7},
    "cfg_float_int2": {"task": "Pendulum-v1", "eval_every": 250.5},
    "cfg_unknown": {"task": "Pendulum-v1", "learning_rate": 1e-3},
    "cfg_negative_seed": {"task": "Pendulum-v1", "seed": -1},
    "cfg_bool_for_int": {"task": "Pendulum-v1", "total_steps": True},
}


@pytest.fixture(scope="module")
def places(tmp_path_factory) -> dict[str, str]:
    """A saved run, a plain file, config files, and an empty working folder."""
    tmp = tmp_path_factory.mktemp("bad_inputs")
    saved = tmp / "saved"
    threads = torch.get_num_threads()
    code = main(
        [
            "train",
            "--task",
            "Pendulum-v1",
            "--total-steps",
            "200",
            "--init-random-steps",
            "100",
            "--frames-per-batch",
            "50",
        ]
        + ["--hidden-sizes", "16", "16", "--batch-size", "16", "--buffer-size", "500", "--eval-every", "100"]
        + [
            "--eval-episodes",
            "1",
            "--checkpoint-every",
            "100",
            "--threads",
            "1",
            "--no-progress",
            "--run-dir",
            str(saved),
        ]
    )
    torch.set_num_threads(threads)
    assert code == 0 and [p.name for p in ck.list_checkpoints(saved)] == ["step_000000100.pt", "step_000000200.pt"]
    out = {"tmp": str(tmp), "saved": str(saved), "file": str(tmp / "afile.txt")}
    (tmp / "afile.txt").write_text("not a folder\n")
    for name, data in CONFIG_FILES.items():
        (tmp / f"{name}.json").write_text(json.dumps(data))
        out[name] = str(tmp / f"{name}.json")
    (tmp / "cfg_garbage.json").write_text("garbage{")
    (tmp / "cfg_nan_tau.json").write_text('{"task": "Pendulum-v1", "tau": NaN}')
    (tmp / "cfg_dir.json").mkdir()
    out.update(
        cfg_garbage=str(tmp / "cfg_garbage.json"),
        cfg_nan_tau=str(tmp / "cfg_nan_tau.json"),
        cfg_dir=str(tmp / "cfg_dir.json"),
        cfg_missing=str(tmp / "cfg_missing.json"),
    )
    (tmp / "cwd").mkdir()
    return out


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() if p.is_file() else b"<dir>" for p in sorted(folder.rglob("*"))}


def _tripwire(what: str):
    def fail(*args, **kwargs):
        raise AssertionError(f"a bad input got as far as {what}")

    return fail


@pytest.fixture
def tripwires(monkeypatch):
    """Training envs, networks, evaluation and the sweep pool must never be reached."""
    from td3_rl.cli import pool
    from td3_rl.trainers import assembly, evaluate

    monkeypatch.setattr(assembly, "make_env", _tripwire("building the training env"))
    monkeypatch.setattr(assembly, "make_actor", _tripwire("building the networks"))
    monkeypatch.setattr(evaluate, "evaluate_policy", _tripwire("evaluating"))
    monkeypatch.setattr(pool, "run_jobs", _tripwire("starting the sweep's runs"))


def test_there_are_at_least_100_cases():
    assert len(CASES) >= 100 and len({name for name, _, _ in CASES}) == len(CASES)


@pytest.mark.parametrize(("name", "argv", "message"), CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_exit_2_and_touches_nothing(name, argv, message, places, tripwires, monkeypatch, capsys):
    monkeypatch.chdir(places["cwd"] if "cwd" in places else Path(places["tmp"]) / "cwd")
    saved = Path(places["saved"])
    before = _snapshot(saved)
    args = [a.format(**places) for a in argv]
    lock = None
    if name == "locked run folder":
        from td3_rl.run_folder.lock import RunLock

        lock = RunLock(saved).acquire()
    try:
        try:
            code = main(args)
        except SystemExit as exc:  # argparse's own errors
            code = exc.code
    finally:
        if lock is not None:
            lock.release()
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1, err
    assert message in lines[0] and "Traceback" not in err
    assert _snapshot(saved) == before
    assert list((Path(places["tmp"]) / "cwd").iterdir()) == []


@pytest.mark.parametrize("argv", [TRAIN, SWEEP, "recipe"], ids=["train", "sweep", "recipe"])
def test_a_misspelt_kernel_setting_is_refused(argv, places, tripwires, monkeypatch, capsys):
    from td3_rl._fast.mkl_kernels import ENV
    from td3_rl.cli import run_recipe
    from td3_rl.trainers.config import TD3Config

    monkeypatch.chdir(Path(places["tmp"]) / "cwd")
    monkeypatch.setenv(ENV, "of")
    if argv == "recipe":
        with pytest.raises(SystemExit) as exc:
            run_recipe(TD3Config(task="Pendulum-v1"), ["--no-progress", "--run-dir", NEW.format(**places)])
        code = exc.value.code
    else:
        code = main([a.format(**places) for a in argv])
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(lines) == 1
    assert lines[0].endswith(f"error: {ENV}='of' must be 'auto' (the default) or 'off'")
    assert list((Path(places["tmp"]) / "cwd").iterdir()) == []
