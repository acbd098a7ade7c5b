"""How often a uniformly random agent reaches the goal of ppo_hetero_centralized's maps (thesis
Sec. 3.4.2 gives 4.6% of games for the skilled agent in Setup 3, 2.8% through the corridor).

    python benchmarks/random_agent_hetero.py --setup 3 --agent skilled --games 400

Prints one JSON line per 50 games (running figures) and a last one with the totals: success rate
with its standard error, the share of games won through the shortcut, the mean steps of the won games.
"""
import argparse
import json
import math
import os
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import ppo_hetero_centralized as ph  # noqa: E402


def play(setup, skilled, games, seed, max_steps, report=None):
    """Totals over `games` random games; report(row) is called every 50 games with the running ones."""
    args = ph.resolve_args(ph.Args(setup=setup))
    with tempfile.TemporaryDirectory() as tmp:
        wad = os.path.join(tmp, "map.wad")
        ph.build_map(wad, setup, args.spawn)
        env = ph.MyWayHome(wad, setup, skilled)
        rng = np.random.default_rng(seed)
        won = through = 0
        lengths = []
        try:
            for g in range(1, games + 1):
                env.reset(seed=seed + g)
                shortcut = False
                for step in range(1, max_steps + 1):
                    _, reward, terminated, _, info = env.step(int(rng.integers(env.action_space.n)))
                    shortcut |= info["shortcut"]
                    if terminated:
                        won += 1
                        through += shortcut
                        lengths.append(step)
                        break
                row = totals(g, won, through, lengths)
                if report is not None and (g % 50 == 0 or g == games):
                    report(row)
        finally:
            env.close()
    return row


def totals(games, won, through, lengths):
    p = won / games
    return {"games": games, "success_rate": p, "standard_error": math.sqrt(p * (1 - p) / games),
            "success_through_shortcut": through / games,
            "mean_steps_of_successes": float(np.mean(lengths)) if lengths else float("nan")}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--setup", type=int, choices=(1, 2, 3), default=3)
    p.add_argument("--agent", choices=("skilled", "non_skilled"), default="skilled")
    p.add_argument("--games", type=int, default=400)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--max-steps", type=int, default=None,
                   help="the episode cap; default the script's (2100 in Setups 1, 2, 2600 in Setup 3)")
    args = p.parse_args(argv)
    if args.max_steps is None:
        args.max_steps = ph.resolve_args(ph.Args(setup=args.setup)).max_episode_steps
    if args.games <= 0 or args.max_steps <= 0:
        p.error("--games and --max-steps must be positive")
    play(args.setup, args.agent == "skilled", args.games, args.seed, args.max_steps,
         report=lambda row: print(json.dumps({"setup": args.setup, "agent": args.agent, **row}), flush=True))


if __name__ == "__main__":
    main()
