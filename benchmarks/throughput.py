"""Throughput of the MiniGrid scripts: raw env stepping vs. training, on this machine.

    python benchmarks/throughput.py              # 3 repeats of ~200k frames each
    python benchmarks/throughput.py --quick      # one short repeat (a smoke check)

Raw stepping uses the script's own vector-env setup (16 envs, random actions), both the
in-process SyncVectorEnv (--env-workers 0) and the default grouped env (--env-workers 1).
Training runs the script with its defaults as a subprocess and reads its summary.json.
The machine is noisy: repeats alternate between the measurements and medians are printed.
Run it on an otherwise idle machine.
"""
import argparse
import glob
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MINIGRID_SCRIPTS = sorted(os.path.basename(p)[:-3] for p in glob.glob(os.path.join(ROOT, "ppo_*.py")) if "hetero" not in p)


def raw_sps(script, env_id, env_workers, frames):
    sys.path.insert(0, ROOT)
    mod = __import__(script)
    args = mod._replace(mod.Args(), env_id=env_id, env_workers=env_workers)
    mod.register_thesis_envs()
    envs = mod.make_envs(args, tempfile.gettempdir())
    envs.reset(seed=mod.env_seeds(1, args.num_envs))
    rng = np.random.default_rng(0)
    n_actions = envs.single_action_space.n
    start, n = time.perf_counter(), 0
    while n < frames:
        envs.step(rng.integers(0, n_actions, args.num_envs))
        n += args.num_envs
    sps = n / (time.perf_counter() - start)
    envs.close()
    return sps


def train_sps(script, env_id, frames, extra=()):
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, os.path.join(ROOT, f"{script}.py"), "--env-id", env_id,
               "--total-timesteps", str(frames), "--run-name", "bench", "--progress-interval", "1e9", *extra]
        subprocess.run(cmd, cwd=tmp, check=True, stdout=subprocess.DEVNULL)
        with open(os.path.join(tmp, "runs", "bench", "summary.json")) as f:
            return json.load(f)["SPS"]


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env-id", default="MiniGrid-MultiRoom-N7-S4-v0")
    p.add_argument("--scripts", nargs="+", default=MINIGRID_SCRIPTS, help="default: every MiniGrid script")
    p.add_argument("--frames", type=int, default=204_800)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--quick", action="store_true", help="one repeat of 20,480 frames")
    a = p.parse_args()
    if a.quick:
        a.frames, a.repeats = 20_480, 1
    results = {}
    for _ in range(a.repeats):
        results.setdefault("raw, SyncVectorEnv", []).append(raw_sps(a.scripts[0], a.env_id, 0, a.frames))
        results.setdefault("raw, grouped (default)", []).append(raw_sps(a.scripts[0], a.env_id, 1, a.frames))
        for s in a.scripts:
            results.setdefault(f"train {s}", []).append(train_sps(s, a.env_id, a.frames))
    raw = statistics.median(results["raw, SyncVectorEnv"])
    print(f"{a.env_id}, 16 envs, {a.frames:,} frames x {a.repeats}, {os.cpu_count()} cores")
    print(f"{'what':28s} {'median SPS':>10s} {'/ raw sync':>10s}   all")
    for name, v in results.items():
        m = statistics.median(v)
        print(f"{name:28s} {m:10,.0f} {m / raw:10.2f}   {', '.join(f'{x:,.0f}' for x in v)}")
    return results


if __name__ == "__main__":
    main()
