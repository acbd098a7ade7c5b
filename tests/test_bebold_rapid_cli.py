"""ppo_bebold.py and ppo_rapid_bebold.py as a user runs them: bad input, smoke runs, BC schedules,
level reseeding, determinism and resume."""
import json
import zlib

import numpy as np
import pytest
import torch

from conftest import assert_one_line_error, read_jsonl, run_main
import ppo_bebold as pb
import ppo_rapid_bebold as pr

SMALL = ["--env", "MiniGrid-Empty-5x5-v0", "--num-envs", "4", "--num-steps", "32", "--num-minibatches", "2",
         "--total-timesteps", "512", "--progress-interval", "1000"]


@pytest.mark.parametrize("module, argv, message", [
    (pb, ["--env", "MiniGrid-KeyCorridorS4R4-v1"], "did you mean"),
    (pb, ["--num-levels", "-1"], "--num-levels must not be negative"),
    (pb, ["--num-envs", "3", "--num-minibatches", "5"], "not divisible by --num-minibatches"),
    (pr, ["--env", "MiniGrid-MultiRoom-N7-S9-v0"], "did you mean"),
    (pr, ["--bc-ratio", "4-1"], "--bc-ratio must look like 4:1"),
    (pr, ["--w1", "-0.1"], "--w1 must not be negative"),
    (pr, ["--buffer-size", "0"], "--buffer-size must be positive"),
    (pr, ["--bc-updates-per-episode", "0"], "--bc-updates-per-episode must be positive"),
    (pr, ["--buffer-size", "100", "--bc-batch-size", "256"], "--bc-batch-size 256 is larger than --buffer-size"),
    (pr, ["--bc-ratio", "4:²"], "--bc-ratio must look like 4:1"),
    # options the run would silently ignore
    (pr, ["--bc-ratio", "4:1"], "--bc-ratio needs --bc-schedule ratio"),
    (pr, ["--im", "none", "--beta", "0.01"], "--beta needs an intrinsic reward"),
    (pr, ["--im", "none", "--count-key", "grid"], "--count-key needs an intrinsic reward"),
    (pb, ["--network", "default", "--activation", "tanh"], "--activation needs --network lightweight"),
])
def test_bad_input_is_one_line_before_any_work(module, argv, message, capsys, monkeypatch):
    assert_one_line_error(module, argv, message, capsys, monkeypatch)


def test_bebold_smoke_run(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    summary = run_main(pb, SMALL + ["--run-name", "b", "--eval-episodes", "2"])
    rows = read_jsonl(tmp_path / "runs" / "b" / "metrics.jsonl")
    assert [r["global_step"] for r in rows[:4]] == [128, 256, 384, 512]
    assert rows[0]["charts/beta"] == pytest.approx(0.005)
    assert rows[0]["charts/intrinsic_reward"] > 0  # the frontier bonus is paid on a fresh run
    assert rows[-1]["eval/episodes"] == 2
    assert summary["global_step"] == 512 and summary["unique_states"] > 0


@pytest.mark.parametrize("extra", [
    ["--episodic-scaling", "none", "--network", "default"],
    ["--episodic-scaling", "ep", "--count-key", "grid"],
    ["--num-levels", "3", "--network", "default"],
])
def test_bebold_options_run(extra, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert run_main(pb, SMALL + extra + ["--run-name", "o"])["global_step"] == 512


def test_rapid_smoke_run_logs_the_diagnostics(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    summary = run_main(pr, SMALL + ["--run-name", "r", "--bc-batch-size", "16", "--buffer-size", "200"])
    rows = read_jsonl(tmp_path / "runs" / "r" / "metrics.jsonl")
    for key in ("rapid/w0_S_ext", "rapid/w1_S_local", "rapid/w2_S_global", "rapid/xi", "rapid/levels",
                "rapid/top_level_share", "charts/discounted_return_ext", "charts/discounted_return_int",
                "losses/bc_loss"):
        assert key in rows[-1], key
    assert all(r["rapid/buffer_size"] <= 200 for r in rows)
    assert 0 < rows[-1]["rapid/w1_S_local"] <= 0.1  # S_local is at most 1
    assert summary["global_step"] == 512


def test_rapid_episode_schedule_runs_five_bc_steps_per_finished_episode(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    # a batch of 100: BC waits for a buffer that holds one (RAPID's code too), then runs per episode
    run_main(pr, SMALL + ["--run-name", "e", "--bc-batch-size", "100", "--buffer-size", "200"])
    rows = read_jsonl(tmp_path / "runs" / "e" / "metrics.jsonl")
    finished = np.diff([0] + [r["charts/episodes"] for r in rows])
    assert finished.sum() > 0
    full = [r["rapid/buffer_size"] >= 100 for r in rows]
    assert any(full) and not all(full), [r["rapid/buffer_size"] for r in rows]
    for r, n, f in zip(rows, finished, full):
        assert r["rapid/offpolicy_updates"] == (n if f else 0)
        assert r["rapid/bc_steps"] == 5 * r["rapid/offpolicy_updates"]
    assert rows[-1]["rapid/xi"] == pytest.approx(sum(r["rapid/offpolicy_updates"] for r in rows) / len(rows))


def test_rapid_ratio_schedule(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    run_main(pr, SMALL + ["--run-name", "q", "--bc-batch-size", "8", "--bc-schedule", "ratio", "--bc-ratio", "2:1",
                          "--bc-updates-per-episode", "3", "--total-timesteps", "768"])
    rows = read_jsonl(tmp_path / "runs" / "q" / "metrics.jsonl")
    assert [r["rapid/offpolicy_updates"] for r in rows] == [0, 1, 0, 1, 0, 1]
    assert [r["rapid/bc_steps"] for r in rows] == [0, 3, 0, 3, 0, 3]
    assert rows[-1]["rapid/xi"] == pytest.approx(0.5)


def level_of(env):
    """The hash RAPID's LevelId puts in info["level"], read off a sub-env just after its reset."""
    u = env.unwrapped
    return zlib.crc32(u.grid.encode().tobytes() + np.array([*u.agent_pos, u.agent_dir], np.uint8).tobytes())


@pytest.mark.parametrize("module", [pb, pr])
def test_num_levels_reseeds_every_reset_from_k_levels(module, tmp_path):
    args = module.Args(env_id="MiniGrid-MultiRoom-N7-S4-v0", num_envs=3, num_levels=4)
    module.check_args(args)  # registers the thesis's MultiRoom layouts
    envs = module.make_envs(args, str(tmp_path))
    _, info = envs.reset(seed=module.env_seeds(args.seed, 3))
    seen = {level_of(e) for e in envs.envs}
    resets = 0
    for _ in range(1500):
        _, _, term, trunc, info = envs.step(envs.action_space.sample())
        for i in np.flatnonzero(term | trunc):  # SAME_STEP autoreset: env i is already on its next level
            seen.add(level_of(envs.envs[i]))
            resets += 1
            if module is pr:
                assert info["level"][i] == level_of(envs.envs[i])
    envs.close()
    assert resets >= 20  # MultiRoom-N7-S4 episodes last at most 140 steps
    assert seen == set(pr.level_hashes(args))  # exactly the K fixed levels, every one of them
    assert len(seen) == 4
    other = pr.level_hashes(pr.Args(env_id=args.env_id, num_levels=4, seed=2))
    assert not set(other) & seen  # another seed, other levels
    assert "level" not in info or module is pr  # BeBold needs no level ids


def test_without_num_levels_every_episode_is_a_new_level(tmp_path):
    args = pr.Args(env_id="MiniGrid-MultiRoom-N7-S4-v0", num_envs=2)
    pr.check_args(args)  # registers the thesis's MultiRoom layouts
    envs = pr.make_envs(args, str(tmp_path))
    _, info = envs.reset(seed=pr.env_seeds(1, 2))
    levels = list(info["level"])
    for _ in range(600):
        _, _, _, _, info = envs.step(envs.action_space.sample())
        if "level" in info:
            levels += list(info["level"][info["_level"]])
    envs.close()
    assert len(levels) > 8 and len(set(levels)) == len(levels)


def test_rapid_logs_the_share_of_each_fixed_level(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    # Empty-5x5 has one layout only: MultiRoom-N2-S4 has a different one per seed
    run_main(pr, SMALL[2:] + ["--env", "MiniGrid-MultiRoom-N2-S4-v0", "--run-name", "l", "--num-levels", "2",
                              "--bc-batch-size", "8"])
    last = read_jsonl(tmp_path / "runs" / "l" / "metrics.jsonl")[-1]
    shares = [last["rapid/level_share/0"], last["rapid/level_share/1"]]
    assert sum(shares) == pytest.approx(1.0)
    assert last["rapid/levels"] <= 2


def test_rapid_same_seed_gives_identical_metrics(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for name, seed in (("a", "3"), ("b", "3"), ("c", "4")):
        run_main(pr, SMALL + ["--run-name", name, "--seed", seed, "--bc-batch-size", "8"])
    a, b, c = ((tmp_path / "runs" / n / "metrics.jsonl").read_bytes() for n in "abc")
    assert a == b and a != c


def test_rapid_resume_carries_the_buffer_on(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    first = SMALL[:-4] + ["--save-model", "--checkpoint-interval", "2", "--run-name", "r", "--bc-batch-size", "8",
                          "--progress-interval", "1000"]
    run_main(pr, first + ["--total-timesteps", "256"])
    path = tmp_path / "runs" / "r" / "checkpoint.pt"
    ckpt = pr.load_checkpoint(path)
    n_episodes = ckpt["buffer"]["next_episode"]
    assert n_episodes > 0 and len(ckpt["buffer"]["actions"]) > 0
    assert len(ckpt["bc_optimizer"]["state"]) > 0
    # BC's own Adam at --bc-learning-rate (the thesis's 1e-4), PPO's at --learning-rate
    assert ckpt["bc_optimizer"]["param_groups"][0]["lr"] == 1e-4
    assert ckpt["optimizer"]["param_groups"][0]["lr"] == 3e-4
    run_main(pr, first + ["--total-timesteps", "512", "--resume", str(path)])
    after = pr.load_checkpoint(path)
    assert after["update"] == 4 and after["buffer"]["next_episode"] > n_episodes
    assert after["totals"]["offpolicy"] >= ckpt["totals"]["offpolicy"] > 0
    assert run_main(pr, first + ["--total-timesteps", "768", "--resume", str(path), "--im", "counts"]) == 2
    # the buffer's scores were ranked with the checkpoint's w: a resume must not rank on with other w
    capsys.readouterr()
    assert run_main(pr, first + ["--total-timesteps", "768", "--resume", str(path), "--w1", "0.5"]) == 2
    assert "the checkpoint has w1=0.1" in capsys.readouterr().err


@pytest.mark.parametrize("module", [pb, pr])
def test_the_original_single_env_rollout(module, tmp_path, monkeypatch):
    # RAPID's own PPO, with the flags the docstrings give: 1 env x 128 steps, 4 minibatches of 32
    monkeypatch.chdir(tmp_path)
    argv = ["--env", "MiniGrid-Empty-5x5-v0", "--num-envs", "1", "--num-steps", "128", "--num-minibatches", "4",
            "--learning-rate", "1e-4", "--total-timesteps", "256", "--run-name", "one"]
    summary = run_main(module, argv + (["--bc-batch-size", "8"] if module is pr else []))
    config = json.loads((tmp_path / "runs" / "one" / "config.json").read_text())
    assert config["num_minibatches"] == 4 and config["learning_rate"] == 1e-4 and summary["global_step"] == 256
    steps = []
    real = module.ppo_update

    def spy(agent, optimizer, args, b, device):  # count the optimiser's steps in each PPO update
        count, step = [0], optimizer.step
        optimizer.step = lambda *a, **k: (count.__setitem__(0, count[0] + 1), step(*a, **k))[1]
        out = real(agent, optimizer, args, b, device)
        optimizer.step = step
        steps.append((b["obs"].shape[0], count[0]))
        return out

    monkeypatch.setattr(module, "ppo_update", spy)
    run_main(module, argv + ["--run-name", "mb"] + (["--bc-batch-size", "8"] if module is pr else []))
    assert steps == [(128, 4 * 4), (128, 4 * 4)]  # 4 epochs of the thesis's 4 minibatches of 32


@pytest.mark.parametrize("module", [pb, pr])
def test_default_minibatch_and_learning_rate(module):
    # 16 x 128 = 2048 per update in 16 minibatches of 128, lr 3e-4 (both scripts' docstrings say why)
    args = module.Args()
    module.check_args(args)
    assert (args.num_minibatches, args.learning_rate) == (16, 3e-4)


@pytest.mark.parametrize("extra", [
    ["--im", "none"],
    ["--im", "counts", "--w0", "0", "--w2", "0.01"],
    ["--im", "counts-first", "--count-key", "grid", "--num-levels", "2"],
    ["--im", "none", "--bc-max-grad-norm", "0.5", "--bc-learning-rate", "3e-4"],  # BC as before Dec 15 2026
])
def test_rapid_options_run(extra, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    clips = []  # the max_grad_norm of every BC step
    real_bc = pr.bc_update
    monkeypatch.setattr(pr, "bc_update", lambda agent, opt, buffer, batch, clip, device: (
        clips.append(clip), real_bc(agent, opt, buffer, batch, clip, device))[1])
    summary = run_main(pr, SMALL + extra + ["--run-name", "o", "--bc-batch-size", "8", "--save-model"])
    rows = read_jsonl(tmp_path / "runs" / "o" / "metrics.jsonl")
    assert summary["global_step"] == 512
    old_bc = "--bc-learning-rate" in extra  # BC's lr and clip as before Dec 15 2026; else 1e-4 and none
    bc_lr = pr.load_checkpoint(tmp_path / "runs" / "o" / "checkpoint.pt")["bc_optimizer"]["param_groups"][0]["lr"]
    assert bc_lr == (3e-4 if old_bc else 1e-4)
    assert clips and set(clips) == {0.5 if old_bc else None}
    if extra[1] == "none":  # RAPID alone: no intrinsic reward at all
        assert all(r["charts/intrinsic_reward"] == 0.0 for r in rows)
        assert all(np.isnan(r["charts/unique_states"]) for r in rows) and summary["unique_states"] is None
    else:
        assert rows[0]["charts/intrinsic_reward"] > 0
        assert rows[-1]["charts/unique_states"] == summary["unique_states"] > 0
    if "--w0" in extra:
        assert rows[-1]["rapid/w0_S_ext"] == 0.0
    assert any(r["losses/bc_grad_norm"] > 0 for r in rows)  # the BC steps' gradient norm is logged


@pytest.mark.parametrize("module", [pb, pr])
def test_tanh_activation_of_the_lightweight_mlps(module, tmp_path, monkeypatch):
    """--activation tanh: the MLPs of RAPID's and the thesis's ch. 5 code (thesis grids use it)."""
    agent = module.Agent((7, 7, 3), 7, "lightweight", activation="tanh")
    kinds = {type(m) for m in agent.modules()}
    assert torch.nn.Tanh in kinds and torch.nn.ReLU not in kinds
    assert torch.nn.ReLU in {type(m) for m in module.Agent((7, 7, 3), 7, "lightweight").modules()}
    monkeypatch.chdir(tmp_path)
    built = []
    real_init = module.Agent.__init__

    def init(self, *a, **k):
        real_init(self, *a, **k)
        built.append({type(m) for m in self.modules()})

    monkeypatch.setattr(module.Agent, "__init__", init)
    args = SMALL + ["--run-name", "t", "--activation", "tanh"] + (["--bc-batch-size", "8"] if module is pr else [])
    assert run_main(module, args)["global_step"] == 512
    assert torch.nn.Tanh in built[0] and torch.nn.ReLU not in built[0]  # the flag reached the network
