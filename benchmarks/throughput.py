"""Throughput of the MiniGrid scripts on this machine, in the three ways a run meets a machine:

    alone    one run, nothing else running
    pair     two runs at once (two seeds, what a user does): their SPS added up, and / alone
    pinned   one run restricted to one CPU (`taskset -c 0`, a one-CPU cluster task), and / alone

plus raw env stepping (the scripts' SyncVectorEnv, 16 envs, random actions) for reference.

    python benchmarks/throughput.py                         # ppo_counts, 3 repeats of ~200k frames
    python benchmarks/throughput.py --scripts ppo_counts ppo_bebold --repeats 1
    python benchmarks/throughput.py --quick                 # one short repeat (a smoke check)
    python benchmarks/throughput.py --profile               # where one run's time goes, per frame

Training runs the script with its defaults as a subprocess and reads its summary.json (SPS over
the training loop). The machine is noisy: repeats alternate between the measurements and
medians are printed. Run it on an otherwise idle machine.
"""
import argparse
import glob
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MINIGRID_SCRIPTS = sorted(os.path.basename(p)[:-3] for p in glob.glob(os.path.join(ROOT, "ppo_*.py")) if "hetero" not in p)


def raw_sps(script, env_id, frames):
    sys.path.insert(0, ROOT)
    mod = __import__(script)
    args = mod._replace(mod.Args(), env_id=env_id)
    mod.check_common_args(args)  # registers the thesis's MultiRoom layouts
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


def train_sps(script, env_id, frames, copies=1, pin=False):
    """SPS of each of `copies` runs started together (seeds 1, 2, ...), optionally on CPU 0 only."""
    with tempfile.TemporaryDirectory() as tmp:
        procs = []
        for k in range(copies):
            cmd = [sys.executable, os.path.join(ROOT, f"{script}.py"), "--env-id", env_id, "--seed", str(k + 1),
                   "--total-timesteps", str(frames), "--run-name", f"bench{k}", "--progress-interval", "1e9"]
            if pin:
                cmd = ["taskset", "-c", "0"] + cmd
            procs.append(subprocess.Popen(cmd, cwd=tmp, stdout=subprocess.DEVNULL))
        for p in procs:
            if p.wait() != 0:
                raise SystemExit(f"{script} failed (exit {p.returncode})")
        sps = []
        for k in range(copies):
            with open(os.path.join(tmp, "runs", f"bench{k}", "summary.json")) as f:
                sps.append(json.load(f)["SPS"])
        return sps


def profile(script, env_id, frames):
    """Wall time per frame of the parts of one training run in this process (timers wrapped around
    the env step, the PPO update, and in the rollout the network's forward, the action distribution
    and the autoreset/key helpers); the rest is the loop's own bookkeeping and the method's bonus."""
    import gymnasium as gym
    import torch

    sys.path.insert(0, ROOT)
    mod = __import__(script)
    spent, inside = {}, {"update": False}

    def timed(owner, name, key):
        f = getattr(owner, name)

        def wrapper(*a, **k):
            start = time.perf_counter()
            if key == "PPO update":
                inside["update"] = True
            try:
                return f(*a, **k)
            finally:
                part = None if inside["update"] and key != "PPO update" else key  # the update's own: in it
                if key == "PPO update":
                    inside["update"] = False
                if part is not None:
                    spent[part] = spent.get(part, 0.0) + time.perf_counter() - start
        setattr(owner, name, wrapper)
        return owner, name, f

    dist = torch.distributions.Categorical
    patches = [timed(gym.vector.SyncVectorEnv, "step", "env step (SyncVectorEnv)"),
               timed(mod, "ppo_update", "PPO update"), timed(mod.Agent, "forward", "network forward, rollout"),
               timed(dist, "__init__", "Categorical, rollout"), timed(dist, "sample", "Categorical, rollout"),
               timed(dist, "log_prob", "Categorical, rollout"), timed(mod, "split_autoreset", "autoreset, state keys"),
               timed(mod, "state_keys", "autoreset, state keys"), timed(mod, "compute_gae", "GAE")]
    try:
        with tempfile.TemporaryDirectory() as tmp:
            cwd = os.getcwd()
            os.chdir(tmp)
            try:
                summary = mod.main(["--env-id", env_id, "--total-timesteps", str(frames), "--run-name", "profile",
                                    "--progress-interval", "1e9"])
            finally:
                os.chdir(cwd)
    finally:
        for owner, name, f in patches:
            setattr(owner, name, f)
    n = summary["global_step"]
    total = n / summary["SPS"]
    spent["rest of the loop"] = total - sum(spent.values())
    print(f"{script}, {env_id}, {n:,} frames, {summary['SPS']:,.0f} SPS (timers on)")
    print(f"{'part':28s} {'ms/frame':>9s} {'share':>6s}")
    for part, s in sorted(spent.items(), key=lambda kv: -kv[1]):
        print(f"{part:28s} {1e3 * s / n:9.4f} {s / total:6.1%}")
    return {part: 1e3 * s / n for part, s in spent.items()}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env-id", default="MiniGrid-MultiRoom-N7-S4-v0")
    p.add_argument("--scripts", nargs="+", default=["ppo_counts"], choices=MINIGRID_SCRIPTS)
    p.add_argument("--frames", type=int, default=204_800)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--quick", action="store_true", help="one repeat of 4,096 frames (a smoke check)")
    p.add_argument("--profile", action="store_true", help="where the time of one run of the first script goes")
    a = p.parse_args(argv)
    if a.quick:
        a.frames, a.repeats = 4_096, 1
    if a.profile:
        return profile(a.scripts[0], a.env_id, a.frames)
    can_pin = shutil.which("taskset") is not None
    results = {}
    for _ in range(a.repeats):
        results.setdefault("raw stepping", []).append(raw_sps(a.scripts[0], a.env_id, a.frames))
        for s in a.scripts:
            results.setdefault(f"{s} alone", []).append(train_sps(s, a.env_id, a.frames)[0])
            results.setdefault(f"{s} pair (sum)", []).append(sum(train_sps(s, a.env_id, a.frames, copies=2)))
            if can_pin:
                results.setdefault(f"{s} pinned to 1 CPU", []).append(train_sps(s, a.env_id, a.frames, pin=True)[0])
    med = {name: statistics.median(v) for name, v in results.items()}
    print(f"{a.env_id}, 16 envs, {a.frames:,} frames x {a.repeats}, {os.cpu_count()} cores")
    print(f"{'what':34s} {'median SPS':>10s} {'/ alone':>8s} {'/ raw':>6s}   all")
    for name, v in results.items():
        alone = med.get(f"{name.split(' ')[0]} alone")
        ratio = f"{med[name] / alone:8.2f}" if alone and not name.endswith("alone") else " " * 8
        print(f"{name:34s} {med[name]:10,.0f} {ratio} {med[name] / med['raw stepping']:6.2f}   "
              f"{', '.join(f'{x:,.0f}' for x in v)}")
    if not can_pin:
        print("taskset not found: the pinned mode was not measured")
    return med


if __name__ == "__main__":
    main()
