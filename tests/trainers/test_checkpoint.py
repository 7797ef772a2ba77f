"""Checkpoint files: atomic writes, rotation, damaged/foreign files, RNG, env state, policy."""

from __future__ import annotations

import io
import pickle
import random

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded

import td3_rl.trainers.checkpoint as ck
from td3_rl import TargetUpdater, TD3Loss, make_actor, make_critic
from td3_rl.envs.state import env_state, restore_env_state
from td3_rl.envs.tasks import make_env
from td3_rl.trainers.config import TD3Config
from td3_rl.trainers.hook import DelayedUpdateHook
from td3_rl.trainers.policy import load_policy


def _tiny(step: int) -> dict:
    return {"format": ck.FORMAT, "version": ck.VERSION, "step": step}


def test_save_rotates_after_writing(tmp_path):
    for step in (10, 20, 30, 40):
        path = ck.save_checkpoint(tmp_path, _tiny(step), step, keep=2)
    assert [p.name for p in ck.list_checkpoints(tmp_path)] == ["step_000000030.pt", "step_000000040.pt"]
    assert path == ck.list_checkpoints(tmp_path)[-1]
    assert not [p for p in ck.checkpoint_dir(tmp_path).iterdir() if p.name.startswith(".")]  # no temp files
    latest = ck.load_latest(tmp_path)
    assert latest["step"] == 40 and latest["path"] == str(path)


def test_failed_write_keeps_the_previous_checkpoints(tmp_path, monkeypatch):
    ck.save_checkpoint(tmp_path, _tiny(10), 10)
    ck.save_checkpoint(tmp_path, _tiny(20), 20)

    def broken_save(obj, f):
        f.write(b"half a checkpoint")
        raise OSError("disk full")

    monkeypatch.setattr(ck.torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        ck.save_checkpoint(tmp_path, _tiny(30), 30)
    monkeypatch.undo()
    assert [p.name for p in ck.list_checkpoints(tmp_path)] == ["step_000000010.pt", "step_000000020.pt"]
    assert not [p for p in ck.checkpoint_dir(tmp_path).iterdir() if p.name.startswith(".")]
    assert ck.load_latest(tmp_path)["step"] == 20


def test_truncated_file_is_a_clear_error(tmp_path):
    path = ck.save_checkpoint(tmp_path, {**_tiny(10), "w": torch.randn(1000)}, 10)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ck.CheckpointError, match="truncated or corrupt"):
        ck.load_latest(tmp_path)


@pytest.mark.parametrize(
    "content",
    [
        lambda p: torch.save({"state_dict": torch.zeros(2)}, p),  # a torch file, not ours
        lambda p: p.write_text("hello"),  # not a torch file
        lambda p: p.write_bytes(pickle.dumps(TensorDictModule)),  # a pickle that would run code
        lambda p: torch.save({**_tiny(10), "version": ck.VERSION + 1}, p),  # from the future
    ],
)
def test_foreign_files_are_refused(tmp_path, content):
    folder = ck.checkpoint_dir(tmp_path)
    folder.mkdir()
    content(folder / "step_000000010.pt")
    with pytest.raises(ck.CheckpointError):
        ck.load_latest(tmp_path)


def test_missing_folder_or_checkpoint(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        ck.load_latest(tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match="holds no checkpoint"):
        ck.load_latest(tmp_path)
    with pytest.raises(FileNotFoundError, match="holds no checkpoint"):
        load_policy(tmp_path)


def test_rng_state_round_trip_through_a_file(tmp_path):
    torch.manual_seed(1), np.random.seed(1), random.seed(1)
    ck.save_checkpoint(tmp_path, {**_tiny(1), "rng": ck.rng_state()}, 1)
    first = (torch.rand(3), np.random.rand(3), random.random())
    ck.set_rng_state(ck.load_latest(tmp_path)["rng"])
    second = (torch.rand(3), np.random.rand(3), random.random())
    assert torch.equal(first[0], second[0]) and np.array_equal(first[1], second[1]) and first[2] == second[2]


def _rollout_obs(env, td, n):
    out = []
    for _ in range(n):
        td = env.step(td.set("action", torch.full((1,), 0.5)))
        out.append(td["next", "observation"].clone())
        td = td["next"]
    return torch.stack(out), td


def test_classic_control_env_continues_exactly():
    env = make_env("Pendulum-v1", seed=0)
    td = env.reset()
    _, td = _rollout_obs(env, td, 7)
    state = env_state(env, td)
    assert state["exact"]
    buf = io.BytesIO()
    torch.save(state, buf)
    state = torch.load(io.BytesIO(buf.getvalue()), weights_only=True)  # plain data only
    expected, _ = _rollout_obs(env, td.clone(), 5)

    other = make_env("Pendulum-v1", seed=123)
    carrier = other.reset()
    assert restore_env_state(other, state, carrier)
    got, _ = _rollout_obs(other, carrier, 5)
    assert torch.equal(got, expected)


def test_physics_env_is_not_claimed_exact():
    env = make_env("inverted_pendulum", seed=0)
    env.reset()
    state = env_state(env)
    assert state is not None and not state["exact"]
    assert not restore_env_state(make_env("inverted_pendulum", seed=1), state)
    env.close()


def test_load_policy_rebuilds_the_actor(tmp_path):
    spec = Bounded(-2.0, 2.0, shape=(1,))
    cfg = TD3Config(task="Pendulum-v1", hidden_sizes=(8, 8), run_dir=str(tmp_path))
    actor = make_actor(spec, 3, hidden_sizes=cfg.hidden_sizes)
    loss = TD3Loss(actor, make_critic(spec, 3, hidden_sizes=cfg.hidden_sizes), action_spec=spec)
    with torch.no_grad():
        for p in loss.actor_network_params.values(True, True):
            p.add_(0.3)  # differ from a fresh init
    hook = DelayedUpdateHook(
        loss,
        torch.optim.Adam(list(loss.qvalue_network_params.values(True, True))),
        torch.optim.Adam(list(loss.actor_network_params.values(True, True))),
        TargetUpdater(loss),
    )
    payload = ck.make_payload(
        step=5,
        config=cfg,
        loss_module=loss,
        hook=hook,
        actor=actor,
        action_low=spec.space.low,
        action_high=spec.space.high,
        obs_dim=3,
    )
    ck.save_checkpoint(tmp_path, payload, 5)
    policy, loaded_cfg = load_policy(tmp_path)
    assert loaded_cfg == cfg
    obs = TensorDict({"observation": torch.randn(6, 3)}, [6])
    assert torch.equal(policy(obs.clone())["action"], actor(obs.clone())["action"])


def test_load_policy_with_mismatched_actor(tmp_path):
    spec = Bounded(-1.0, 1.0, shape=(1,))
    cfg = TD3Config(task="Pendulum-v1", hidden_sizes=(8,))
    actor = make_actor(spec, 3, hidden_sizes=(4,))  # not what the config says
    payload = {
        **_tiny(1),
        "config": cfg.to_dict(),
        "policy": {
            "state_dict": actor.state_dict(),
            "action_low": spec.space.low,
            "action_high": spec.space.high,
            "obs_dim": 3,
        },
    }
    ck.save_checkpoint(tmp_path, payload, 1)
    with pytest.raises(ck.CheckpointError, match="cannot rebuild the actor"):
        load_policy(tmp_path)


@pytest.mark.parametrize("storage", ["memory", "memmap"])
@pytest.mark.parametrize("filled", [300, 1000, 1700])  # part-filled, exactly full, wrapped around
def test_replay_buffer_round_trip_stores_only_written_rows(tmp_path, storage, filled):
    from td3_rl.data.replay import make_replay_buffer

    def buffer(folder):
        return make_replay_buffer(capacity=1000, batch_size=8, storage=storage, scratch_dir=tmp_path / folder)

    def rows(n, start):
        x = torch.arange(start, start + n, dtype=torch.float32)
        return TensorDict(
            {
                "observation": x[:, None].expand(n, 4).clone(),
                "next": {"reward": x[:, None], "done": torch.zeros(n, 1, dtype=torch.bool)},
            },
            [n],
        )

    saved = buffer("a")
    for start in range(0, filled, 100):
        saved.extend(rows(min(100, filled - start), start))
    f = io.BytesIO()
    torch.save(ck.buffer_state(saved), f)
    size = f.tell()
    f.seek(0)
    loaded = buffer("b")
    ck.load_buffer_state(loaded, torch.load(f, weights_only=True))

    assert len(loaded) == len(saved) == min(filled, 1000)
    n = len(saved)
    torch.testing.assert_close(loaded.storage[:n]["observation"], saved.storage[:n]["observation"])
    full = saved.storage._storage.bytes()  # every row of the capacity
    assert (size < 0.6 * full) if filled < 1000 else (size > full), (size, full)
    torch.manual_seed(0)
    a = saved.sample()
    torch.manual_seed(0)
    b = loaded.sample()
    torch.testing.assert_close(a["observation"], b["observation"])
    # Both keep writing where the saved one stopped, with the capacity intact.
    saved.extend(rows(150, 5000))
    loaded.extend(rows(150, 5000))
    assert len(loaded) == len(saved) and loaded.storage._storage.batch_size == torch.Size([1000])
    torch.testing.assert_close(loaded.storage[: len(saved)]["observation"], saved.storage[: len(saved)]["observation"])


def test_the_format_tag_is_the_one_older_runs_carry():
    """Runs saved before the package moved to tiers carry this tag; changing it strands them."""
    from td3_rl.trainers import checkpoint

    assert checkpoint.FORMAT == "td3_rl.checkpoint"
