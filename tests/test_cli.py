"""ppo_counts.py as a user runs it: bad input, smoke runs, outputs, determinism, resume."""
import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

import ppo_counts as pc
import conftest
from conftest import ROOT, hide_module, read_jsonl

SMALL = ["--env", "MiniGrid-Empty-5x5-v0", "--num-envs", "4", "--num-steps", "32", "--num-minibatches", "2",
         "--total-timesteps", "512", "--progress-interval", "1000"]


def run_main(argv):
    return conftest.run_main(pc, argv)


@pytest.mark.parametrize("argv, message", [
    (["--env", "MiniGrid-MultiRom-N7-S4-v0"], "did you mean MiniGrid-MultiRoom-N7-S4-v0"),
    (["--env", "CartPole-v1"], "not a MiniGrid env"),
    (["--num-envs", "3", "--num-minibatches", "5"], "not divisible by --num-minibatches"),
    (["--num-steps", "0"], "--num-steps must be positive"),
    (["--total-timesteps", "-5"], "--total-timesteps must be positive"),
    (["--total-timesteps", "1000"], "smaller than one batch"),
    (["--beta", "-0.1"], "--beta must not be negative"),
    (["--ent-coef", "-1"], "--ent-coef must not be negative"),
    (["--gamma", "1.5"], "--gamma must be in [0, 1]"),
    (["--learning-rate", "0"], "--learning-rate must be positive"),
    (["--max-grad-norm", "0"], "--max-grad-norm must be positive"),  # 0 would zero every gradient
    (["--beta-schedule", "ngu", "--num-envs", "1", "--num-minibatches", "1"], "ngu needs at least 2 envs"),
    (["--beta-decay-smoothness", "0", "--beta-schedule", "parametric"], "--beta-decay-smoothness must be positive"),
    (["--adaptive-window", "-1"], "--adaptive-window must not be negative"),
    # options the run would silently ignore
    (["--adaptive-window", "1000"], "--adaptive-window needs --beta-schedule adaptive"),
    (["--beta-decay-smoothness", "1.0", "--beta-schedule", "adaptive"], "--beta-decay-smoothness needs"),
    (["--activation", "tanh"], "--activation needs --network lightweight"),
    (["--resume", "/nonexistent/checkpoint.pt"], "no checkpoint file"),
])
def test_bad_input_is_one_line_before_any_work(argv, message, capsys, monkeypatch):
    conftest.assert_one_line_error(pc, argv, message, capsys, monkeypatch)


def test_missing_optional_package_for_video(capsys, monkeypatch):
    hide_module(monkeypatch, "moviepy")
    assert run_main(["--capture-video"]) == 2
    assert "moviepy" in capsys.readouterr().err


def test_bad_input_prints_no_traceback_from_the_command_line(tmp_path):
    out = subprocess.run([sys.executable, os.path.join(ROOT, "ppo_counts.py"), "--env", "MiniGrid-Nope-v0"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert "Traceback" not in out.stderr and out.stderr.count("\n") == 1
    assert not (tmp_path / "runs").exists()


def test_smoke_run_writes_config_metrics_and_summary(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    summary = run_main(SMALL + ["--run-name", "smoke", "--eval-episodes", "3"])
    run = tmp_path / "runs" / "smoke"
    config = json.loads((run / "config.json").read_text())
    assert config["env_id"] == "MiniGrid-Empty-5x5-v0" and config["num_envs"] == 4
    rows = read_jsonl(run / "metrics.jsonl")
    assert [r["update"] for r in rows[:4]] == [1, 2, 3, 4]
    assert [r["global_step"] for r in rows[:4]] == [128, 256, 384, 512]
    for key in ("charts/episodic_return", "charts/episodic_length", "charts/intrinsic_reward", "charts/beta",
                "losses/value_loss", "losses/policy_loss", "losses/entropy", "losses/approx_kl",
                "losses/clipfrac", "losses/explained_variance"):
        assert key in rows[0], key
    assert rows[0]["charts/beta"] == pytest.approx(0.005)
    assert rows[-1]["eval/episodes"] == 3  # the evaluation line
    timing = read_jsonl(run / "timing.jsonl")
    assert timing[0]["charts/SPS"] > 0
    saved = json.loads((run / "summary.json").read_text())
    assert saved == json.loads(json.dumps(summary))
    assert saved["global_step"] == 512 and saved["interrupted"] is False
    assert saved["optimal_return"] is None and saved["frames_to_optimal"] is None
    assert saved["episodes"] > 0


@pytest.mark.parametrize("extra", [
    ["--beta-schedule", "parametric", "--network", "lightweight"],
    ["--beta-schedule", "adaptive", "--adaptive-window", "2", "--episodic-scaling", "ep"],
    ["--beta-schedule", "ngu", "--episodic-scaling", "first", "--count-key", "grid"],
    ["--anneal-lr", "--norm-adv", "--clip-vloss", "--target-kl", "0.01", "--divide-by-one-plus-beta"],
])
def test_options_run(extra, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    divided = []  # what train passes for --divide-by-one-plus-beta
    real_combine = pc.combine_rewards
    monkeypatch.setattr(pc, "combine_rewards", lambda r_ext, r_int, beta, divide=False: (
        divided.append(divide), real_combine(r_ext, r_int, beta, divide))[1])
    summary = run_main(SMALL + extra + ["--run-name", "opt"])
    assert divided == [("--divide-by-one-plus-beta" in extra)] * 4
    rows = read_jsonl(tmp_path / "runs" / "opt" / "metrics.jsonl")
    assert summary["global_step"] == 512 and len(rows) == 4
    if "parametric" in extra:  # beta decays along Eq. 4.7
        assert rows[0]["charts/beta"] > rows[-1]["charts/beta"]
    if "ngu" in extra:  # mean of the per-env betas, the last env's being 0
        assert rows[0]["charts/beta"] == pytest.approx(float(pc.ngu_betas(0.005, 4, 0.5).mean()))
    if "--anneal-lr" in extra:
        assert rows[-1]["charts/learning_rate"] < rows[0]["charts/learning_rate"]


def test_same_seed_gives_identical_metrics(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for name in ("a", "b"):
        run_main(SMALL + ["--run-name", name, "--seed", "7"])
    run_main(SMALL + ["--run-name", "c", "--seed", "8"])
    a, b, c = ((tmp_path / "runs" / n / "metrics.jsonl").read_bytes() for n in "abc")
    assert a == b
    assert a != c


def test_resume_carries_state_on(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    first = SMALL[:-4] + ["--beta-schedule", "adaptive", "--save-model", "--checkpoint-interval", "2",
                          "--run-name", "r", "--progress-interval", "1000"]
    run_main(first + ["--total-timesteps", "256"])
    ckpt_path = tmp_path / "runs" / "r" / "checkpoint.pt"
    ckpt = pc.load_checkpoint(ckpt_path)
    assert ckpt["update"] == 2 and ckpt["global_step"] == 256
    counts_before = dict(ckpt["counts"])
    assert [len(h) for h in ckpt["adaptive"]["history"]] == [2] * 4
    assert "state" in ckpt["optimizer"] and len(ckpt["optimizer"]["state"]) > 0

    summary = run_main(first + ["--total-timesteps", "512", "--resume", str(ckpt_path)])
    rows = read_jsonl(tmp_path / "runs" / "r" / "metrics.jsonl")
    assert [r["update"] for r in rows] == [1, 2, 3, 4]
    assert [r["global_step"] for r in rows] == [128, 256, 384, 512]
    assert summary["global_step"] == 512
    after = pc.load_checkpoint(ckpt_path)
    assert after["update"] == 4
    assert [len(h) for h in after["adaptive"]["history"]] == [4] * 4  # schedule history went on
    for key, n in counts_before.items():  # counts went on from the checkpoint's
        assert after["counts"][key] >= n
    assert sum(after["counts"].values()) == 512
    assert after["tracker"]["episodes"] >= ckpt["tracker"]["episodes"]


def test_resume_refuses_a_different_setup(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    run_main(SMALL + ["--run-name", "r", "--save-model"])
    ckpt = str(tmp_path / "runs" / "r" / "checkpoint.pt")
    assert run_main(SMALL + ["--resume", ckpt, "--network", "lightweight"]) == 2
    assert "network" in capsys.readouterr().err


def test_sigterm_stops_at_a_safe_point_and_can_resume(tmp_path):
    cmd = [sys.executable, os.path.join(ROOT, "ppo_counts.py")] + SMALL[:-4] + [
        "--total-timesteps", "1000000", "--run-name", "sig", "--progress-interval", "1000"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    metrics = tmp_path / "runs" / "sig" / "metrics.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and not (metrics.exists() and metrics.read_text().count("\n") >= 2):
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    summary = json.loads((tmp_path / "runs" / "sig" / "summary.json").read_text())
    assert summary["interrupted"] is True and summary["global_step"] < 1_000_000
    rows = read_jsonl(metrics)
    assert rows[-1]["global_step"] == summary["global_step"]  # the metrics file is complete
    ckpt = pc.load_checkpoint(tmp_path / "runs" / "sig" / "checkpoint.pt")
    assert ckpt["global_step"] == summary["global_step"]


def test_track_with_wandb_offline(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("WANDB_MODE", "offline")
    run_main(SMALL + ["--run-name", "w", "--track"])
    wandb_dir = tmp_path / "runs" / "w" / "wandb"
    assert wandb_dir.is_dir()
    assert any(p.name.startswith("offline-run") for p in wandb_dir.iterdir())


def test_track_logs_every_metrics_row_to_wandb_at_its_step(tmp_path, monkeypatch):
    """What wandb receives: each metrics.jsonl row (and its timing) at the row's global_step, and
    the summary's numbers; a resumed run goes on in the same wandb run (its id, resume="allow")."""
    import wandb

    monkeypatch.chdir(tmp_path)
    logged, inits = [], []

    class FakeRun:
        summary = {}

        def log(self, row, step):
            logged.append((step, row))

        def finish(self):
            pass

    monkeypatch.setattr(wandb, "init", lambda **kw: inits.append(kw) or FakeRun())
    run_main(SMALL + ["--run-name", "w", "--track", "--save-model"])
    rows = read_jsonl(tmp_path / "runs" / "w" / "metrics.jsonl")
    assert [step for step, _ in logged] == [r["global_step"] for r in rows]
    for (_, got), row in zip(logged, rows):  # NaN (no episode ended yet) equals NaN here
        assert "charts/SPS" in got and all(k in got and (got[k] == v or v != v and got[k] != got[k])
                                           for k, v in row.items() if k != "global_step")
    assert FakeRun.summary["global_step"] == 512
    run_main(SMALL + ["--resume", "runs/w/checkpoint.pt", "--total-timesteps", "640", "--track"])
    assert inits[0]["resume"] == inits[1]["resume"] == "allow" and inits[0]["id"] == inits[1]["id"] == "w"


def test_capture_video_records_env_0(tmp_path, monkeypatch):
    import moviepy  # noqa: F401  (pinned in requirements.txt: this test must run, not skip)
    monkeypatch.chdir(tmp_path)
    run_main(SMALL + ["--run-name", "v", "--capture-video"])
    videos = list((tmp_path / "runs" / "v" / "videos").glob("*.mp4"))
    assert videos and all(v.stat().st_size > 0 for v in videos)


@pytest.mark.parametrize("threads, expected", [("2", [2]), ("0", [])], ids=["two", "torch's default"])
def test_torch_threads_are_what_the_run_asks(threads, expected, tmp_path, monkeypatch):
    """--torch-threads N sets N torch threads before training (the default 1 keeps two runs, or a
    one-CPU task, fast); 0 leaves torch's own choice."""
    monkeypatch.chdir(tmp_path)
    calls = []
    monkeypatch.setattr(torch, "set_num_threads", calls.append)
    assert isinstance(run_main(SMALL + ["--torch-threads", threads]), dict)
    assert calls == expected
    assert pc.Args().torch_threads == 1


@pytest.mark.parametrize("deterministic", [True, False])
def test_seeded_device_sets_cudnn_determinism_as_asked(deterministic, monkeypatch):
    monkeypatch.setattr(torch.backends.cudnn, "deterministic", not deterministic)
    device = pc.seeded_device(pc.Args(torch_deterministic=deterministic, torch_threads=0))
    assert torch.backends.cudnn.deterministic is deterministic and device.type in ("cpu", "cuda")
