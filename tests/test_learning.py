"""A short learning run: PPO + counts must solve an easy MiniGrid env in a small budget."""
import ppo_counts as pc


def test_learns_empty_8x8(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    # A random policy gets ~0.1 here (it rarely reaches the goal within 256 steps); a solved
    # env gives ~0.96. Seed 1 reached 0.85 at ~50k frames on this machine.
    summary = pc.main(["--env", "MiniGrid-Empty-8x8-v0", "--total-timesteps", "150000", "--seed", "1",
                       "--optimal-return", "0.85", "--run-name", "learn", "--progress-interval", "1000"])
    assert summary["frames_to_optimal"] is not None, summary
    assert summary["final_episodic_return"] >= 0.85
