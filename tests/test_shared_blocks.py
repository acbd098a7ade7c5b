"""The blocks marked `# [shared:NAME]` ... `# [/shared:NAME]` must be identical in every script
that has them, so that `diff ppo_counts.py ppo_X.py` shows only the algorithm."""
import glob
import os
import re

import pytest

from conftest import ROOT

MINIGRID_BLOCKS = {"env", "env_details", "networks", "run"}
SCRIPTS = sorted(glob.glob(os.path.join(ROOT, "ppo_*.py")))
MINIGRID_SCRIPTS = [s for s in SCRIPTS if "hetero" not in os.path.basename(s)]
# Blocks shared by a family of scripts, beyond the ones every MiniGrid script has: chapter 4's
# envs, the NGU beta (only where a thesis experiment runs it), the neural IM parts, chapter 5's levels.
FAMILY_BLOCKS = {
    "ppo_counts.py": {"make_env", "agent_ngu", "beta", "ppo_ngu"},
    "ppo_rnd.py": {"make_env", "agent_ngu", "beta", "ppo_ngu", "im", "im_norm"},
    "ppo_ride.py": {"make_env", "agent_ngu", "beta", "ppo_ngu", "im", "im_norm", "dynamics"},
    "ppo_icm.py": {"make_env", "agent", "ppo", "im", "im_norm", "dynamics"},
    "ppo_bebold.py": {"levels", "agent", "ppo"},
    "ppo_rapid_bebold.py": {"levels", "agent", "ppo"},
}


def blocks(path):
    text = open(path).read()
    found = {}
    for m in re.finditer(r"^# \[shared:(\w+)\][^\n]*\n(.*?)^# \[/shared:\1\]", text, re.S | re.M):
        assert m.group(1) not in found, f"{path}: block {m.group(1)} twice"
        found[m.group(1)] = m.group(2)
    opened = set(re.findall(r"^# \[shared:(\w+)\]", text, re.M))
    assert opened == set(found), f"{path}: unclosed shared blocks {opened - set(found)}"
    return found


def test_the_template_exists():
    assert os.path.join(ROOT, "ppo_counts.py") in SCRIPTS


@pytest.mark.parametrize("path", MINIGRID_SCRIPTS, ids=os.path.basename)
def test_minigrid_scripts_have_every_shared_block(path):
    expected = MINIGRID_BLOCKS | FAMILY_BLOCKS[os.path.basename(path)]
    assert set(blocks(path)) == expected


@pytest.mark.parametrize("name", sorted(FAMILY_BLOCKS))
def test_the_family_scripts_exist(name):
    assert os.path.join(ROOT, name) in SCRIPTS


@pytest.mark.parametrize("path", SCRIPTS, ids=os.path.basename)
def test_shared_blocks_match_the_template(path):
    """Each block must equal the first script's (in name order) that has it; the MiniGrid
    blocks must equal ppo_counts.py's."""
    template = blocks(os.path.join(ROOT, "ppo_counts.py"))
    owners = {}
    for other in [os.path.join(ROOT, "ppo_counts.py")] + SCRIPTS:
        for name, body in blocks(other).items():
            owners.setdefault(name, (other, body))
    mine = blocks(path)
    for name, body in mine.items():
        owner, reference = owners[name]
        assert body == reference, f"{os.path.basename(path)}: shared block '{name}' drifted from {os.path.basename(owner)}"
        if name not in template:
            users = [s for s in SCRIPTS if name in blocks(s)]
            assert len(users) >= 2, f"block '{name}' is marked shared but only {os.path.basename(path)} has it"


def test_scripts_import_no_repo_module():
    local = {os.path.splitext(os.path.basename(p))[0] for p in glob.glob(os.path.join(ROOT, "*.py"))}
    local |= {d for d in os.listdir(ROOT) if os.path.isdir(os.path.join(ROOT, d)) and not d.startswith(".")}
    for path in SCRIPTS:
        for line in open(path):
            m = re.match(r"\s*(?:from|import)\s+([\w.]+)", line)
            if m:
                assert m.group(1).split(".")[0] not in local, f"{path}: {line.strip()}"


@pytest.mark.parametrize("path", SCRIPTS, ids=os.path.basename)
def test_no_line_over_110_characters(path):
    long = [i for i, line in enumerate(open(path), 1) if len(line.rstrip("\n")) > 110]
    assert not long, f"{os.path.basename(path)}: lines {long} are over 110 characters"


# One layout for every script: what a reader must read sits above a single appendix fence (a line
# starting "# =====") within a budget of lines, the method starts in the first 45% of the file,
# train is above the fence, and the run management (checks, checkpoints) below it.
LAYOUT = {  # script: (the method's first line, most lines above the fence)
    "ppo_counts.py": ("class CountBonus", 450), "ppo_bebold.py": ("class BeBoldBonus", 450),
    "ppo_rnd.py": ("class RND(", 550), "ppo_ride.py": ("def ride_bonus", 550),
    "ppo_icm.py": ("def icm_bonus", 550), "ppo_rapid_bebold.py": ("class RankingBuffer", 550),
    "ppo_hetero_centralized.py": ("class Critic", 700),
}


@pytest.mark.parametrize("name", sorted(LAYOUT))
def test_layout_fence_budget_and_method_position(name):
    lines = open(os.path.join(ROOT, name)).read().splitlines()
    fences = [i for i, line in enumerate(lines) if line.startswith("# =====")]
    assert len(fences) == 1, f"{name}: {len(fences)} lines start with '# =====', not one"
    fence, (method, budget) = fences[0], LAYOUT[name]
    assert fence <= budget, f"{name}: {fence} lines above the appendix fence, the budget is {budget}"
    first = lambda prefix: next(i for i, line in enumerate(lines) if line.startswith(prefix))
    assert first(method) < 0.45 * len(lines), f"{name}: {method} starts at line {first(method) + 1}"
    assert first("def train(") < fence
    for run_management in ("def check_args(" if "hetero" not in name else "def resolve_args(",
                           "def save_checkpoint(", "def load_checkpoint("):
        assert first(run_management) > fence, f"{name}: {run_management} is above the fence"
