import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("WANDB_SILENT", "true")


def read_jsonl(path):
    with open(path) as f:
        return [json.loads(line) for line in f]


def run_main(module, argv):
    """module.main(argv), with a SystemExit turned into its code (2 for bad input)."""
    try:
        return module.main(argv)
    except SystemExit as e:
        return e.code


def assert_one_line_error(module, argv, message, capsys, monkeypatch):
    """Bad input: exit 2 with one line on stderr that says `message`, and no env built. In a
    scratch folder: input that is wrongly accepted starts a run, which must not land in the repo's runs/."""
    import tempfile

    monkeypatch.chdir(tempfile.mkdtemp())
    built = []
    monkeypatch.setattr(module, "make_envs", lambda *a, **k: built.append(1))
    assert run_main(module, argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not built


def hide_module(monkeypatch, module_name):
    """Make importing module_name fail (both `import` and importlib), as if it were not installed."""
    monkeypatch.setitem(sys.modules, module_name, None)
