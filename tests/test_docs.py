"""docs/: every place a page points to in a script exists, and every flag it names is real."""
import dataclasses
import importlib
import os
import re

import pytest

from conftest import ROOT

DOCS = os.path.join(ROOT, "docs")
PAGES = sorted(p for p in os.listdir(DOCS)  # a script's page; docs/results.md is the run log
               if p.endswith(".md") and os.path.exists(os.path.join(ROOT, f"ppo_{p[:-3]}.py")))


def test_every_script_has_a_page():
    scripts = {p[len("ppo_"):-3] for p in os.listdir(ROOT) if p.startswith("ppo_") and p.endswith(".py")}
    assert "hetero_centralized" in scripts and scripts <= {p[:-3] for p in PAGES}


@pytest.mark.parametrize("page", PAGES)
def test_symbols_and_sections_exist(page):
    text = open(os.path.join(DOCS, page)).read()
    refs = re.findall(r"`(ppo_\w+\.py): (\w+)`", text)
    assert refs, f"{page} points to nothing in the code"
    for script, name in refs:
        source = open(os.path.join(ROOT, script)).read()
        assert re.search(rf"^(class|def) {name}\b", source, re.M), f"{page}: {script} has no {name}"
    script = f"ppo_{page[:-3]}.py"
    source = open(os.path.join(ROOT, script)).read()
    for section in re.findall(r"`(# [^`]+)`", text.replace("\n  ", " ")):
        assert re.search(rf"^\s*{re.escape(section)}", source, re.M), f"{page}: no section comment '{section}' in {script}"


@pytest.mark.parametrize("page", PAGES)
def test_flags_exist(page):
    module = importlib.import_module(f"ppo_{page[:-3]}")
    fields = {f.name for f in dataclasses.fields(module.Args)}
    text = open(os.path.join(DOCS, page)).read()
    for flag in set(re.findall(r"--([a-z][a-z0-9-]*)", text)):
        name = flag[3:] if flag.startswith("no-") else flag
        assert name.replace("-", "_") in fields or name == "help", f"{page}: --{flag} is not an option of ppo_{page[:-3]}.py"
