"""ppo_rnd.py, ppo_ride.py and ppo_icm.py as a user runs them: bad input, smoke runs, options,
determinism and resume."""
import numpy as np
import pytest
import torch

from conftest import assert_one_line_error, read_jsonl, run_main
import ppo_icm as picm
import ppo_ride as pride
import ppo_rnd as prnd

SMALL = ["--env", "MiniGrid-Empty-5x5-v0", "--num-envs", "4", "--num-steps", "32", "--num-minibatches", "2",
         "--total-timesteps", "512", "--progress-interval", "1000"]
MODULES = [prnd, pride, picm]


@pytest.mark.parametrize("module, argv, message", [
    (prnd, ["--env", "MiniGrid-MultiRoom-N7-S5-v0"], "did you mean"),
    (prnd, ["--obs-norm-init-steps", "-1"], "--obs-norm-init-steps must not be negative"),
    (prnd, ["--im-learning-rate", "0"], "--im-learning-rate must be positive"),
    (pride, ["--forward-coef", "-1"], "--forward-coef must not be negative"),
    (pride, ["--im-epochs", "0"], "--im-epochs must be positive"),
    (pride, ["--adaptive-raw-bonus"], "--adaptive-raw-bonus needs --beta-schedule adaptive"),
    (picm, ["--inverse-coef", "-0.1"], "--inverse-coef must not be negative"),
    (picm, ["--beta", "-1"], "--beta must not be negative"),
    # options the run would silently ignore
    (prnd, ["--no-rnd-obs-norm", "--obs-norm-init-steps", "10"], "--obs-norm-init-steps needs --rnd-obs-norm"),
    (prnd, ["--count-key", "grid"], "--count-key needs --episodic-scaling ep or first"),
    (picm, ["--count-key", "grid", "--episodic-scaling", "none"], "--count-key needs --episodic-scaling"),
    (pride, ["--count-key", "grid", "--episodic-scaling", "none"], "--count-key needs --episodic-scaling"),
    (pride, ["--beta-decay-smoothness", "2"], "--beta-decay-smoothness needs --beta-schedule parametric or ngu"),
    (prnd, ["--adaptive-window", "5", "--beta-schedule", "ngu"], "--adaptive-window needs --beta-schedule adaptive"),
])
def test_bad_input_is_one_line_before_any_work(module, argv, message, capsys, monkeypatch):
    assert_one_line_error(module, argv, message, capsys, monkeypatch)


@pytest.mark.parametrize("module", MODULES, ids=lambda m: m.__name__)
def test_smoke_run(module, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    summary = run_main(module, SMALL + ["--run-name", "s", "--eval-episodes", "2"])
    rows = read_jsonl(tmp_path / "runs" / "s" / "metrics.jsonl")
    assert [r["global_step"] for r in rows[:4]] == [128, 256, 384, 512]
    assert rows[0]["charts/beta"] == pytest.approx(0.05)
    assert rows[0]["charts/intrinsic_reward"] > 0
    loss_key = "losses/rnd_loss" if module is prnd else "losses/forward_loss"
    assert all(np.isfinite(r[loss_key]) for r in rows[:4])
    assert rows[-1]["eval/episodes"] == 2
    assert summary["global_step"] == 512 and "frames_to_optimal" in summary


def test_default_episodic_scaling_per_method():
    assert (prnd.Args().episodic_scaling, pride.Args().episodic_scaling, picm.Args().episodic_scaling) == (
        "none", "ep", "none")
    assert prnd.Args().rnd_obs_norm and prnd.Args().int_reward_norm


@pytest.mark.parametrize("module, extra", [
    (prnd, ["--im-network", "lightweight", "--network", "lightweight", "--episodic-scaling", "first"]),
    (prnd, ["--no-rnd-obs-norm", "--no-int-reward-norm", "--beta-schedule", "parametric"]),
    (pride, ["--im-network", "lightweight", "--beta-schedule", "adaptive", "--count-key", "grid"]),
    (picm, ["--episodic-scaling", "ep", "--im-epochs", "2", "--count-key", "grid"]),
    (pride, ["--no-int-reward-norm"]),
    (picm, ["--int-reward-norm"]),
])
def test_options_run(module, extra, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    summary = run_main(module, SMALL + extra + ["--run-name", "o"])
    rows = read_jsonl(tmp_path / "runs" / "o" / "metrics.jsonl")
    assert summary["global_step"] == 512 and len(rows) == 4
    if module is prnd and "--no-int-reward-norm" in extra:  # the bonus is the raw error
        assert rows[0]["charts/intrinsic_reward"] == pytest.approx(rows[0]["charts/intrinsic_reward_raw"], rel=1e-5)


def test_rnd_intrinsic_reward_is_normalised_by_default(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    run_main(prnd, SMALL + ["--run-name", "n"])
    row = read_jsonl(tmp_path / "runs" / "n" / "metrics.jsonl")[0]
    assert row["charts/intrinsic_reward"] != pytest.approx(row["charts/intrinsic_reward_raw"], rel=1e-3)


@pytest.mark.parametrize("module", [prnd, pride], ids=lambda m: m.__name__)
def test_same_seed_gives_identical_metrics(module, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for name, seed in (("a", "5"), ("b", "5"), ("c", "6")):
        run_main(module, SMALL + ["--run-name", name, "--seed", seed])
    a, b, c = ((tmp_path / "runs" / n / "metrics.jsonl").read_bytes() for n in "abc")
    assert a == b and a != c


def test_rnd_resume_carries_the_module_and_its_statistics_on(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    first = SMALL[:-4] + ["--save-model", "--checkpoint-interval", "2", "--run-name", "r", "--progress-interval", "1000"]
    run_main(prnd, first + ["--total-timesteps", "256"])
    path = tmp_path / "runs" / "r" / "checkpoint.pt"
    ckpt = prnd.load_checkpoint(path)
    count_before = ckpt["obs_rms"]["count"]
    assert count_before > 128 * 4  # the random init steps and two rollouts
    assert len(ckpt["rnd_optimizer"]["state"]) > 0
    run_main(prnd, first + ["--total-timesteps", "512", "--resume", str(path)])
    after = prnd.load_checkpoint(path)
    assert after["update"] == 4
    assert after["obs_rms"]["count"] == pytest.approx(count_before + 2 * 128)
    assert after["return_norm"]["rms"]["count"] > ckpt["return_norm"]["rms"]["count"]
    assert not torch.equal(after["rnd"]["predictor.net.0.weight"], ckpt["rnd"]["predictor.net.0.weight"])
    assert run_main(prnd, first + ["--total-timesteps", "768", "--resume", str(path), "--im-network", "lightweight"]) == 2
    # the input scaling of the checkpoint's networks depends on --rnd-obs-norm: a switch is refused
    assert run_main(prnd, first + ["--total-timesteps", "768", "--resume", str(path), "--no-rnd-obs-norm"]) == 2


def test_ride_resume_carries_the_bonus_normaliser_and_refuses_a_switch(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    first = SMALL[:-4] + ["--save-model", "--checkpoint-interval", "2", "--run-name", "r", "--progress-interval", "1000",
                          "--int-reward-norm"]
    run_main(pride, first + ["--total-timesteps", "256"])
    path = tmp_path / "runs" / "r" / "checkpoint.pt"
    before = pride.load_checkpoint(path)["return_norm"]["rms"]["count"]
    run_main(pride, first + ["--total-timesteps", "512", "--resume", str(path)])
    assert pride.load_checkpoint(path)["return_norm"]["rms"]["count"] > before
    assert run_main(pride, first + ["--total-timesteps", "768", "--resume", str(path), "--no-int-reward-norm"]) == 2
