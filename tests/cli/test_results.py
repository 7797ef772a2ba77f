"""Results on synthetic run folders: curves, the paper's two metrics, tables, plots."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from td3_rl.cli.results import (
    aggregate,
    find_runs,
    last_evaluations_return,
    load_curve,
    load_curves,
    make_figure,
    markdown_table,
    max_average_return,
    per_seed_rows,
    plot_runs,
    summarize,
)


def make_run(root: Path, task: str, seed: int, returns, every: int = 5000, **config) -> Path:
    run = root / task / f"seed{seed}"
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"task": task, "seed": seed, **config}))
    lines = ["step,mean_return,std_return"] + [f"{(i + 1) * every},{r},{0.5}" for i, r in enumerate(returns)]
    (run / "evaluations.csv").write_text("\n".join(lines) + "\n")
    return run


@pytest.fixture
def runs(tmp_path):
    rng = np.random.default_rng(0)
    hop = [make_run(tmp_path, "hopper", s, np.linspace(0, 100, 20) + rng.normal(0, 5, 20)) for s in range(3)]
    cheetah = [make_run(tmp_path, "halfcheetah", s, np.arange(12) * 10.0 + s) for s in range(2)]
    return tmp_path, hop, cheetah


def test_load_curve_reads_steps_returns_and_config(runs):
    _, hop, _ = runs
    c = load_curve(hop[1])
    assert c.task == "hopper" and c.config["seed"] == 1
    assert c.steps.tolist() == [5000 * (i + 1) for i in range(20)]
    assert c.returns.shape == (20,) and np.all(c.stds == 0.5)


def test_find_runs_expands_parent_folders_and_reports_missing(runs, tmp_path):
    root, hop, cheetah = runs
    assert sorted(find_runs([root])) == sorted(hop + cheetah)
    assert find_runs([root / "hopper"]) == hop
    with pytest.raises(FileNotFoundError, match="run folder not found"):
        find_runs([tmp_path / "nope"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no evaluations.csv"):
        find_runs([tmp_path / "empty"])


def test_grouping_by_task_and_by_other_fields(runs):
    root, _, _ = runs
    groups = load_curves([root])
    assert {k: len(v) for k, v in groups.items()} == {"halfcheetah": 2, "hopper": 3}
    by_seed = load_curves([root], key="seed")
    assert {k: len(v) for k, v in by_seed.items()} == {"0": 2, "1": 2, "2": 1}


def test_grouping_by_a_field_older_runs_lack_uses_its_default(tmp_path):
    make_run(tmp_path, "halfcheetah", 0, [1.0, 2.0])  # written before matmul_dtype existed
    make_run(tmp_path / "new", "halfcheetah", 0, [1.0, 2.0], matmul_dtype="bfloat16")
    groups = load_curves([tmp_path], key="matmul_dtype")
    assert {k: len(v) for k, v in groups.items()} == {"float32": 1, "bfloat16": 1}


def test_metrics_match_an_independent_computation(runs):
    _, hop, _ = runs
    curves = [load_curve(r) for r in hop]
    table = np.stack([np.loadtxt(r / "evaluations.csv", delimiter=",", skiprows=1)[:, 1] for r in hop])
    best = table.mean(0).argmax()
    m, s, step = max_average_return(curves)
    assert m == pytest.approx(table.mean(0)[best])
    assert s == pytest.approx(table.std(0)[best])
    assert step == 5000 * (best + 1)
    last = table[:, -10:].mean(1)
    assert last_evaluations_return(curves) == pytest.approx((last.mean(), last.std()))


def test_aggregate_uses_common_steps_of_unfinished_runs(tmp_path):
    a = load_curve(make_run(tmp_path, "reacher", 0, [1, 2, 3, 4]))
    b = load_curve(make_run(tmp_path, "reacher", 1, [3, 4]))
    steps, mean, std = aggregate([a, b])
    assert steps.tolist() == [5000, 10000]
    assert mean.tolist() == [2.0, 3.0] and std.tolist() == [1.0, 1.0]


def test_aggregate_interpolates_runs_on_different_grids(tmp_path):
    a = load_curve(make_run(tmp_path, "ant", 0, [0, 10, 20, 30], every=3000))
    b = load_curve(make_run(tmp_path, "ant", 1, [0, 20], every=7000))
    steps, mean, _ = aggregate([a, b])
    assert steps.tolist() == [7000, 9000, 12000]  # every evaluation step of either run in the common range
    assert mean[1] == pytest.approx((20 + 40 / 7) / 2)  # b at 9000: 0 + 20 * 2/7
    with pytest.raises(ValueError, match="no curves"):
        aggregate([])


def test_summarize_and_markdown_table(runs):
    root, _, _ = runs
    rows = summarize([root])
    cheetah = next(r for r in rows if r["task"] == "halfcheetah")
    # seeds 0 and 1 are the same line offset by 1: mean peaks at the end, std 0.5 everywhere
    assert cheetah == {
        "task": "halfcheetah",
        "runs": 2,
        "steps": 60000,
        "max_mean": 110.5,
        "max_std": 0.5,
        "max_step": 60000,
        "last_mean": pytest.approx(65.5),
        "last_std": pytest.approx(0.5),
    }
    text = markdown_table(rows)
    lines = text.splitlines()
    assert lines[0].startswith("| task | runs |") and len(lines) == 2 + len(rows)
    assert "| halfcheetah | 2 | 60000 | 110.5 ± 0.5 | 60000 | 65.5 ± 0.5 |" in lines
    custom = markdown_table(
        [{"name": "x", "a": 1.234, "b": 0.1}], columns=[("name", "name"), ("a", ("a", "b"))], digits=2
    )
    assert custom.splitlines()[-1] == "| x | 1.23 ± 0.10 |"


def test_empty_evaluations_are_skipped(tmp_path):
    run = make_run(tmp_path, "hopper", 0, [])
    assert load_curve(run).steps.shape == (0,)
    with pytest.raises(ValueError, match="no run has any evaluation"):
        summarize([run])


def test_plot_runs_writes_a_png_per_task_panels(runs, tmp_path):
    root, _, _ = runs
    out = plot_runs([root], tmp_path / "plots" / "curves.png", title="TD3")
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image as mpimg

    height, width, _ = mpimg.imread(out).shape
    assert width > height  # two panels side by side


def test_runs_on_different_grids_sharing_one_step_still_get_a_mean_line(tmp_path):
    # eval_every 3000 and 5000 over 15000 steps: only step 15000 is common to both grids
    make_run(tmp_path, "hopper", 0, [1, 2, 3, 4, 5], every=3000)
    make_run(tmp_path, "hopper", 1, [10, 20, 30], every=5000)
    steps, mean, std = aggregate(load_curves([tmp_path])["hopper"])
    assert steps.tolist() == [5000, 6000, 9000, 10000, 12000, 15000]
    assert mean[-1] == pytest.approx((5 + 30) / 2) and std[-1] == pytest.approx(12.5)
    assert mean[0] == pytest.approx((1 + 2 / 3 + 10) / 2)  # run 0 between 3000 (1) and 6000 (2)
    (ax,) = make_figure([tmp_path]).axes
    (line,) = [ln for ln in ax.lines if ln.get_label() == "mean of 2 run(s)"]
    assert line.get_xdata().tolist() == steps.tolist()


def test_same_grids_keep_their_exact_values(tmp_path):
    a = load_curve(make_run(tmp_path, "ant", 0, [1.0, 2.0, 3.0]))
    b = load_curve(make_run(tmp_path, "ant", 1, [3.0, 4.0, 5.0]))
    steps, mean, _ = aggregate([a, b])
    assert steps.tolist() == [5000, 10000, 15000] and mean.tolist() == [2.0, 3.0, 4.0]


def test_per_seed_rows_give_each_runs_best_last_final_and_first_step_reaching(runs):
    root, hop, _ = runs
    make_run(root, "ant", 7, [1.0, 9.0, 4.0, 6.0])
    rows = per_seed_rows([root / "ant", *hop], last=2, reach=5.0)
    assert rows[0] == {
        "run": str(root / "ant" / "seed7"),
        "task": "ant",
        "seed": 7,
        "steps": 20000,
        "max": 9.0,
        "max_step": 10000,
        "last_mean": 5.0,
        "final": 6.0,
        "reached": 10000,
    }
    for row, run in zip(rows[1:], hop):
        r = load_curve(run).returns
        assert row["seed"] == json.loads((run / "config.json").read_text())["seed"]
        assert row["max"] == r.max() and row["final"] == r[-1] and row["last_mean"] == pytest.approx(r[-2:].mean())
    assert per_seed_rows([root / "ant"], reach=10.0)[0]["reached"] == "never"
    assert "reached" not in per_seed_rows([root / "ant"])[0]


def test_the_per_seed_table_names_the_runs_when_a_task_and_seed_repeat(tmp_path, capsys):
    from td3_rl.cli import main

    make_run(tmp_path / "a", "ant", 0, [1.0, 2.0])
    assert main(["table", str(tmp_path), "--per-seed"]) == 0
    assert capsys.readouterr().out.startswith("| task | seed |")
    make_run(tmp_path / "b", "ant", 0, [3.0, 4.0])
    assert main(["table", str(tmp_path), "--per-seed"]) == 0
    table = capsys.readouterr().out
    assert table.startswith("| run | task | seed |") and str(tmp_path / "b") in table


def test_published_seed_csv_folders_read_like_runs(runs, tmp_path):
    root, hop, _ = runs
    published = tmp_path / "published" / "hopper500k"
    published.mkdir(parents=True)
    for k, run in enumerate(hop):
        (published / f"seed{k}.csv").write_text((run / "evaluations.csv").read_text())
    assert find_runs([published]) == sorted(published.glob("seed*.csv"))
    curve = load_curve(published / "seed2.csv")
    assert curve.task == "hopper500k" and curve.config["seed"] == 2
    np.testing.assert_array_equal(curve.returns, load_curve(hop[2]).returns)
    assert summarize([published])[0] == {**summarize([root / "hopper"])[0], "task": "hopper500k"}


def test_td3_rl_table_prints_no_spread_for_a_single_seed(tmp_path, capsys):
    from td3_rl.cli import main

    make_run(tmp_path / "one", "hopper", 0, [10.0, 30.0, 20.0])
    for s in range(2):
        make_run(tmp_path / "two", "walker2d", s, [10.0 + s, 30.0 + s, 20.0 + s])
    assert main(["table", str(tmp_path / "one"), str(tmp_path / "two"), "--group-by", "task"]) == 0
    lines = capsys.readouterr().out.splitlines()
    hopper = next(line for line in lines if line.startswith("| hopper |"))
    walker = next(line for line in lines if line.startswith("| walker2d |"))
    assert hopper == "| hopper | 1 | 15000 | 30.0 | 10000 | 20.0 |" and "±" not in hopper
    assert walker == "| walker2d | 2 | 15000 | 30.5 ± 0.5 | 10000 | 20.5 ± 0.5 |"


def test_a_run_named_twice_counts_once(runs):
    root, hop, _ = runs
    assert find_runs([root / "hopper", root / "hopper"]) == hop
    assert sorted(find_runs([root / "hopper", hop[0], root])) == sorted(find_runs([root]))
    assert len(find_runs([root])) == 5


@pytest.mark.parametrize(("text", "message"), [("{bad", "cannot be read as a run's config"), ("[1, 2]", "a JSON list")])
def test_a_damaged_config_json_is_named(text, message, tmp_path):
    run = make_run(tmp_path, "hopper", 0, [1.0, 2.0])
    (run / "config.json").write_text(text)
    with pytest.raises(ValueError, match=f"{run / 'config.json'}.*{message}"):
        load_curve(run)
