"""Throughput of ppo_hetero_centralized.py (ViZDoom, two agents) on this machine.

    python benchmarks/throughput_hetero.py            # 3 repeats of 4,500 steps per agent
    python benchmarks/throughput_hetero.py --quick    # one short repeat (a smoke check)

Measures, in total agent steps/s (both agents together):
- raw: both agents' games as the script builds them (Setup 3 defaults: 3 games each, frame
  skip 4, 42x42 frames, 4 stacked), random actions, no learning;
- train: the script with its Setup 3 defaults, with --no-critic-thread (the critic learns after
  the actors, in the training thread), --no-game-thread (the games step in the training thread)
  and with --bf16, as a subprocess (its summary.json: SPS and
  how the wall time splits between the rollout and the learning);
- train beside a busy process: the defaults, --no-critic-thread and --no-game-thread while one
  single-threaded Python loop spins on this machine (a shared machine; the issue asks for at least
  45% of the idle figure);
- train on one CPU: the defaults and --no-game-thread with the run (and so its games) on CPU 0
  only, as a one-CPU cluster task;
- PPO update alone: both agents' actor_update and critic_update on random rollouts, timed: what
  this implementation's update costs per agent step (float32 with and without the critic's
  thread, and --bf16).
It prints the ratios training / raw stepping, shared / idle, with / without the critic's and the
games' threads, and one CPU / idle. (An earlier version printed a "bound" for any implementation from the float32 matmul
peak; bf16 on AMX and the games' idle handoffs made it wrong, so it is gone.) Repeats alternate
between the measurements and medians are printed. The first seconds of a training run (building the maps, starting 6 games) count
too, as they do for a user. Run it on an idle machine.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as the script sets it, for the raw row's frame resizes
import numpy as np  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = "ppo_hetero_centralized"


def raw_sps(steps, map_dir):
    """Random play in both agents' games: agent steps/s."""
    sys.path.insert(0, ROOT)
    ph = __import__(SCRIPT)
    args = ph.resolve_args(ph.Args(map_dir=map_dir))
    wad = ph.map_path(args)
    envs = [ph.make_agent_envs(args, wad, skilled=(k == 0)) for k in range(2)]
    for k, e in enumerate(envs):
        e.reset(seed=[1 + 10000 * (k * e.num_envs + i) for i in range(e.num_envs)])
    rng = np.random.default_rng(0)
    start, n = time.perf_counter(), 0
    while n < 2 * steps:
        for e in envs:
            e.step(rng.integers(0, e.single_action_space.n, e.num_envs))
            n += e.num_envs
    sps = n / (time.perf_counter() - start)
    for e in envs:
        e.close()
    return sps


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


def update_sps(bf16, repeats=5, critic_thread=True):
    """Agent steps/s of the PPO update alone: both agents' actor_update and the UVFA critic's
    critic_update (4 epochs each on a rollout of 50 x 3 states per agent) on random data, timed;
    the critic in a second thread as the script's default, or after the actors."""
    from concurrent.futures import ThreadPoolExecutor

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

    def learn_critic():
        for k, (_, _, b) in enumerate(agents):
            ph.critic_update(critic, critic_opt, b, args, k)

    times = []
    warmup = 1 if repeats > 1 else 0  # the first one warms up (not in a one-repeat smoke check)
    with ThreadPoolExecutor(1) as pool:
        for _ in range(repeats + warmup):
            start = time.perf_counter()
            job = pool.submit(learn_critic) if critic_thread else None
            for k, (actor, actor_opt, b) in enumerate(agents):
                ph.actor_update(actor, actor_opt, b, args, k)
            job.result() if job else learn_critic()
            times.append(time.perf_counter() - start)
    return 2 * T * N / statistics.median(times[warmup:])


BUSY = "while True:\n    pass\n"  # one single-threaded Python loop: another user's job


def train(steps, map_dir, extra=(), where="idle"):
    """One training run's (SPS, share of learning); where: idle, busy (beside the busy loop) or
    one-cpu (the run and its games on CPU 0 only, as a one-CPU cluster task)."""
    spinner = subprocess.Popen([sys.executable, "-c", BUSY]) if where == "busy" else None
    try:
        return _train(steps, map_dir, extra, one_cpu=where == "one-cpu")
    finally:
        if spinner is not None:
            spinner.kill()
            spinner.wait()


def _train(steps, map_dir, extra, one_cpu=False):
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, os.path.join(ROOT, f"{SCRIPT}.py"), "--total-timesteps", str(steps), "--run-name", "bench",
               "--progress-interval", "1e9", "--no-save-images", "--map-dir", map_dir, *extra]
        pin = (lambda: os.sched_setaffinity(0, {0})) if one_cpu else None
        subprocess.run(cmd, cwd=tmp, check=True, stdout=subprocess.DEVNULL, env={**os.environ, "WANDB_MODE": "offline"},
                       preexec_fn=pin)
        with open(os.path.join(tmp, "runs", "bench", "summary.json")) as f:
            s = json.load(f)
    return s["SPS"], s["wall_time_learn_s"] / s["wall_time_s"]


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=4500, help="steps per agent in each training run")
    p.add_argument("--raw-steps", type=int, default=6000, help="steps per agent of random play")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--quick", action="store_true", help="one repeat of 50 steps per agent, one update (a smoke check)")
    p.add_argument("--json", help="also write the medians here")
    a = p.parse_args()
    if a.quick:
        a.steps, a.raw_steps, a.repeats = 50, 100, 1  # 50: one rollout, one update
    if a.steps <= 0 or a.raw_steps <= 0 or a.repeats <= 0:
        p.error("--steps, --raw-steps and --repeats must be positive")
    trains = (("train (defaults)", (), "idle"), ("train --no-critic-thread", ("--no-critic-thread",), "idle"),
              ("train --no-game-thread", ("--no-game-thread",), "idle"), ("train --bf16", ("--bf16",), "idle"),
              ("train (defaults), one busy process beside it", (), "busy"),
              ("train --no-critic-thread, one busy process beside it", ("--no-critic-thread",), "busy"),
              ("train --no-game-thread, one busy process beside it", ("--no-game-thread",), "busy"),
              ("train (defaults), one CPU", (), "one-cpu"),
              ("train --no-game-thread, one CPU", ("--no-game-thread",), "one-cpu"))
    rows = {"raw (random actions)": [], **{name: [] for name, _, _ in trains},
            "PPO update alone": [], "PPO update alone, --no-critic-thread": [], "PPO update alone, --bf16": []}
    learn_frac = {name: [] for name in rows if name.startswith("train")}
    with tempfile.TemporaryDirectory() as map_dir:
        for _ in range(a.repeats):
            rows["raw (random actions)"].append(raw_sps(a.raw_steps, map_dir))
            rows["PPO update alone"].append(update_sps(False, 1 if a.quick else 5))
            rows["PPO update alone, --no-critic-thread"].append(update_sps(False, 1 if a.quick else 5, False))
            rows["PPO update alone, --bf16"].append(update_sps(True, 1 if a.quick else 5))
            for name, extra, where in trains:
                sps, frac = train(a.steps, map_dir, extra, where)
                rows[name].append(sps)
                learn_frac[name].append(frac)
    medians = {name: statistics.median(v) for name, v in rows.items()}
    print(f"{SCRIPT}, Setup 3 defaults, {os.cpu_count()} cores, medians of {a.repeats}")
    print("| what | agent steps/s (both agents) | share of the time in values + PPO update |")
    print("|---|---|---|")
    for name, m in medians.items():
        frac = f"{statistics.median(learn_frac[name]):.0%}" if name in learn_frac else "-"
        print(f"| {name} | {m:,.0f} | {frac} |")
    ratios = {"train / raw": medians["train (defaults)"] / medians["raw (random actions)"],
              "shared / idle": medians["train (defaults), one busy process beside it"] / medians["train (defaults)"],
              "critic thread / none": medians["train (defaults)"] / medians["train --no-critic-thread"],
              "game thread / none": medians["train (defaults)"] / medians["train --no-game-thread"],
              "one CPU / idle": medians["train (defaults), one CPU"] / medians["train (defaults)"]}
    print("ratios: " + ", ".join(f"{k} {v:.2f}" for k, v in ratios.items()))
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"medians": medians, "runs": rows, "learn_fraction": learn_frac, "ratios": ratios}, f, indent=2)
    return medians


if __name__ == "__main__":
    main()
