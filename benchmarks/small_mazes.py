"""Short learning checks on small MultiRoom mazes (3 or 4 rooms of size 4, which minigrid does not
register): one script, several seeds, two flag sets side by side, the 100-episode mean return at a
given frame and at the end. For quick A/B checks of a default (docs/results.md), not for tables.

    python benchmarks/small_mazes.py ppo_bebold --rooms 4 --frames 300000 --at 160000 \
        --a "--vf-coef 0.25" --b "--vf-coef 0.5"
"""
import argparse
import importlib
import json
import math
import os
import shlex
import sys
import tempfile

import gymnasium as gym

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def register(rooms):
    env_id = f"MiniGrid-MultiRoom-N{rooms}-S4-v0"
    if env_id not in gym.registry:
        gym.register(env_id, entry_point="minigrid.envs:MultiRoomEnv",
                     kwargs={"minNumRooms": rooms, "maxNumRooms": rooms, "maxRoomSize": 4})
    return env_id


def return_at(metrics_path, frame):
    """The 100-episode mean logged by the last update at or before `frame` (rows without it, such
    as --eval-interval's, are skipped)."""
    value = float("nan")
    for line in open(metrics_path):
        row = json.loads(line)
        r = row.get("charts/episodic_return")
        if r is not None and row.get("global_step", math.inf) <= frame and not math.isnan(r):
            value = r
    return value


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("script", help="a MiniGrid script's module name, e.g. ppo_bebold")
    p.add_argument("--rooms", type=int, default=4)
    p.add_argument("--frames", type=int, default=300_000)
    p.add_argument("--at", type=int, default=160_000, help="also report the mean at this frame")
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    p.add_argument("--a", default="", help="flags of the first variant (one string)")
    p.add_argument("--b", default="", help="flags of the second variant (one string)")
    args = p.parse_args(argv)
    module = importlib.import_module(args.script)
    env_id = register(args.rooms)
    with tempfile.TemporaryDirectory() as tmp:
        os.chdir(tmp)
        for seed in args.seeds:
            for label, flags in (("a", args.a), ("b", args.b)):
                name = f"{label}_{seed}"
                argv = ["--env", env_id, "--total-timesteps", str(args.frames), "--seed", str(seed),
                        "--torch-threads", "1", "--run-name", name, "--progress-interval", "1e9"]
                summary = module.main(argv + shlex.split(flags))
                at = return_at(os.path.join("runs", name, "metrics.jsonl"), args.at)
                print(json.dumps({"variant": label, "flags": flags, "seed": seed, f"return_at_{args.at}": at,
                                  "final_return": summary["final_episodic_return"]}), flush=True)


if __name__ == "__main__":
    main()
