"""Throughput of ppo_hetero_centralized.py (ViZDoom, two agents) on this machine.

    python benchmarks/throughput_hetero.py            # 3 repeats of 4,500 steps per agent
    python benchmarks/throughput_hetero.py --quick    # one short repeat (a smoke check)

Measures, in total agent steps/s (both agents together):
- raw: both agents' games as the script builds them (Setup 3 defaults: 3 games each, frame
  skip 4, 42x42 frames, 4 stacked), random actions, no learning;
- train: the script with its Setup 3 defaults, and with --bf16, as a subprocess (its
  summary.json: SPS and how the wall time splits between the rollout and the learning);
- PPO update alone: both agents' `ppo_update` on random rollouts, timed: the ceiling that
  4 epochs of the actor and the critic on every rollout put on any training run;
- a bound from the cost of one agent step: the CPU time of the games and their wrappers
  (this process and the game processes, from /proc) plus the floating-point work of the
  rollout's forward passes and the PPO update (torch's FLOP counter) done at this machine's
  float32 matrix-multiply peak, spread perfectly over all cores. No implementation of the
  same algorithm on this machine runs faster.
Repeats alternate between the measurements and medians are printed. The first seconds of a
training run (building the maps, starting 6 games) count too, as they do for a user; runs of
a few thousand steps therefore read a little lower than a long run. Run it on an idle machine.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = "ppo_hetero_centralized"
THREADS = os.cpu_count()  # the matmul peak of the whole machine


def children_cpu_s():
    """CPU seconds (user + system) used so far by the live child processes (the games)."""
    tick, me, total = os.sysconf("SC_CLK_TCK"), str(os.getpid()), 0.0
    for pid in os.listdir("/proc"):
        if pid.isdigit():
            try:
                with open(f"/proc/{pid}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:  # gone meanwhile
                continue
            if fields[1] == me:  # fields[1] is the parent pid; 11, 12 are utime, stime
                total += (int(fields[11]) + int(fields[12])) / tick
    return total


def raw_sps(steps, map_dir):
    """Random play in both agents' games: agent steps/s, and CPU core-seconds per agent step."""
    sys.path.insert(0, ROOT)
    ph = __import__(SCRIPT)
    args = ph.resolve_args(ph.Args(map_dir=map_dir))
    wad = ph.map_path(args)
    envs = [ph.make_agent_envs(args, wad, skilled=(k == 0)) for k in range(2)]
    for k, e in enumerate(envs):
        e.reset(seed=[1 + 10000 * (k * e.num_envs + i) for i in range(e.num_envs)])
    rng = np.random.default_rng(0)
    start, n = time.perf_counter(), 0
    cpu0 = time.process_time() + children_cpu_s()
    while n < 2 * steps:
        for e in envs:
            e.step(rng.integers(0, e.single_action_space.n, e.num_envs))
            n += e.num_envs
    sps = n / (time.perf_counter() - start)
    cpu = (time.process_time() + children_cpu_s() - cpu0) / n
    for e in envs:
        e.close()
    return sps, cpu


def flops_per_agent_step():
    """Floating-point operations per agent step of one training iteration, Setup 3 defaults:
    the actor's forward pass on every state, the critic's pass for the values, and the PPO update."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    sys.path.insert(0, ROOT)
    ph = __import__(SCRIPT)
    args = ph.resolve_args(ph.Args())
    T, N = args.num_steps, args.num_envs_per_agent
    critic = ph.Critic(args.critic)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=args.learning_rate)
    counter = FlopCounterMode(display=False)
    with counter:
        for k, b in enumerate(random_rollouts(args, critic)):
            actor = ph.Actor(b["n"])
            with torch.no_grad():
                probs = torch.softmax(actor(torch.as_tensor(b["obs"]).reshape(T * N, 4, 42, 42)), -1)
                ph.critic_values(critic, b, probs.reshape(T, N, -1), k, b["lstm0"])
            ph.ppo_update(actor, torch.optim.Adam(actor.parameters()), critic, critic_opt, b, args, k)
    return counter.get_total_flops() / (2 * T * N)


def matmul_peak_flops(threads):
    """This machine's float32 matrix-multiply rate (2048 x 2048, best of 3), FLOP/s."""
    import torch

    torch.set_num_threads(threads)
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    a @ b
    best = 0.0
    for _ in range(3):
        start = time.perf_counter()
        for _ in range(5):
            a @ b
        best = max(best, 5 * 2 * 2048 ** 3 / (time.perf_counter() - start))
    return best


def random_rollouts(args, critic):
    """One random rollout per agent, shaped as the script's (skilled first)."""
    sys.path.insert(0, ROOT)
    ph = __import__(SCRIPT)
    T, N = args.num_steps, args.num_envs_per_agent
    out = []
    for n in (ph.N_UNION, ph.N_UNION - 1):
        out.append({"n": n, "obs": np.random.rand(T, N, 4, 42, 42).astype(np.float32),
                    "act": np.random.randint(0, n, (T, N)),
                    "start": np.zeros((T, N), np.float32), "logp": np.full((T, N), -np.log(n), np.float32),
                    "adv": np.random.randn(T, N).astype(np.float32), "ret_ext": np.random.rand(T, N).astype(np.float32),
                    "ret_int": np.random.rand(T, N).astype(np.float32), "lstm0": critic.initial_state(N)})
    return out


def update_bound_sps(bf16, repeats=5):
    """Agent steps/s that the PPO update alone allows: both agents' ppo_update (4 epochs of the
    actor and the UVFA critic on a rollout of 50 x 3 states each) on random data, timed. No
    training run can be faster than this, whatever the games and the rollout cost."""
    import torch

    sys.path.insert(0, ROOT)
    ph = __import__(SCRIPT)
    args = ph.resolve_args(ph.Args(bf16=bf16))
    torch.set_num_threads(args.torch_threads)
    T, N = args.num_steps, args.num_envs_per_agent
    critic = ph.Critic(args.critic, bf16)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=args.learning_rate, eps=args.adam_eps)
    agents = []
    for b in random_rollouts(args, critic):
        actor = ph.Actor(b["n"], bf16)
        agents.append((actor, torch.optim.Adam(actor.parameters(), lr=args.learning_rate, eps=args.adam_eps), b))
    times = []
    for _ in range(repeats + 1):  # the first one warms up
        start = time.perf_counter()
        for k, (actor, actor_opt, b) in enumerate(agents):
            ph.ppo_update(actor, actor_opt, critic, critic_opt, b, args, k)
        times.append(time.perf_counter() - start)
    return 2 * T * N / statistics.median(times[1:])


def train(steps, map_dir, extra=()):
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, os.path.join(ROOT, f"{SCRIPT}.py"), "--total-timesteps", str(steps), "--run-name", "bench",
               "--progress-interval", "1e9", "--no-save-images", "--map-dir", map_dir, *extra]
        subprocess.run(cmd, cwd=tmp, check=True, stdout=subprocess.DEVNULL, env={**os.environ, "WANDB_MODE": "offline"})
        with open(os.path.join(tmp, "runs", "bench", "summary.json")) as f:
            s = json.load(f)
    return s["SPS"], s["wall_time_learn_s"] / s["wall_time_s"]


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=4500, help="steps per agent in each training run")
    p.add_argument("--raw-steps", type=int, default=6000, help="steps per agent of random play")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--quick", action="store_true", help="one repeat of 300 steps per agent")
    p.add_argument("--json", help="also write the medians here")
    a = p.parse_args()
    if a.quick:
        a.steps, a.raw_steps, a.repeats = 300, 300, 1
    if a.steps <= 0 or a.raw_steps <= 0 or a.repeats <= 0:
        p.error("--steps, --raw-steps and --repeats must be positive")
    rows = {"raw (random actions)": [], "train (defaults)": [], "train --bf16": [],
            "PPO update alone (bound)": [], "PPO update alone, --bf16 (bound)": []}
    learn_frac = {"train (defaults)": [], "train --bf16": []}
    env_cpu, peaks = [], []
    with tempfile.TemporaryDirectory() as map_dir:
        for _ in range(a.repeats):
            sps, cpu = raw_sps(a.raw_steps, map_dir)
            rows["raw (random actions)"].append(sps)
            env_cpu.append(cpu)
            peaks.append(matmul_peak_flops(THREADS))
            rows["PPO update alone (bound)"].append(update_bound_sps(False, 1 if a.quick else 5))
            rows["PPO update alone, --bf16 (bound)"].append(update_bound_sps(True, 1 if a.quick else 5))
            for name, extra in (("train (defaults)", ()), ("train --bf16", ("--bf16",))):
                sps, frac = train(a.steps, map_dir, extra)
                rows[name].append(sps)
                learn_frac[name].append(frac)
    medians = {name: statistics.median(v) for name, v in rows.items()}
    print(f"{SCRIPT}, Setup 3 defaults, {os.cpu_count()} cores, medians of {a.repeats}")
    print("| what | agent steps/s (both agents) | share of the time in values + PPO update |")
    print("|---|---|---|")
    for name, m in medians.items():
        frac = f"{statistics.median(learn_frac[name]):.0%}" if name in learn_frac else "-"
        print(f"| {name} | {m:,.0f} | {frac} |")
    # the cost bound: per agent step, the games' CPU time and the FLOPs at the matmul peak, on all cores
    cores, flops, peak, cpu = os.cpu_count(), flops_per_agent_step(), max(peaks), statistics.median(env_cpu)
    bound = 1.0 / (cpu / cores + flops / peak)
    print(f"bound from the cost of an agent step: {bound:,.0f} agent steps/s (games and wrappers "
          f"{1e3 * cpu:.2f} CPU-ms per step; rollout forward passes and PPO update {flops / 1e6:.1f} MFLOP per step "
          f"at the float32 matmul peak of {peak / 1e9:.0f} GFLOP/s on {THREADS} threads; {cores} cores)")
    cost = {"bound_sps": bound, "env_cpu_s_per_step": cpu, "flops_per_step": flops, "matmul_peak_flops": peak,
            "cores": cores}
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"medians": medians, "runs": rows, "learn_fraction": learn_frac, "cost": cost}, f, indent=2)
    return medians


if __name__ == "__main__":
    main()
