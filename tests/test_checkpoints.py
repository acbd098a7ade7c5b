"""Checkpoints hold only tensors, numbers, strings, lists and dicts: they load with
torch.load(weights_only=True), so a checkpoint passed around runs no code when loaded. One
that holds anything else (an older script's pickled numpy arrays) is refused in one line."""
import os
import signal

import numpy as np
import pytest
import torch

from conftest import run_main
import ppo_bebold as pb
import ppo_counts as pc
import ppo_hetero_centralized as ph
import ppo_icm as picm
import ppo_rapid_bebold as pr
import ppo_ride as pride
import ppo_rnd as prnd

SMALL = ["--num-envs", "2", "--num-steps", "32", "--total-timesteps", "128", "--num-minibatches", "2",
         "--torch-threads", "1", "--progress-interval", "1000"]
EXTRA = {pr: ["--env", "MiniGrid-Empty-5x5-v0", "--bc-batch-size", "8"], prnd: [], pride: [], picm: [], pc: [], pb: []}
HETERO = ["--num-steps", "8", "--total-timesteps", "16", "--num-envs-per-agent", "2", "--obs-norm-init-steps", "4",
          "--torch-threads", "1", "--progress-interval", "1000", "--no-save-images", "--curiosity-type", "rnd",
          "--config", "IC_CC", "--setup", "1"]


def checkpoint_of(module, tmp_path):
    if module is ph:
        argv = HETERO + ["--map-dir", str(tmp_path / "maps")]
    else:
        argv = SMALL + EXTRA[module]
    assert isinstance(run_main(module, argv + ["--run-name", "c", "--save-model"]), dict)
    return tmp_path / "runs" / "c" / "checkpoint.pt"


@pytest.mark.parametrize("module", [pc, pb, pr, prnd, pride, picm, ph], ids=lambda m: m.__name__)
def test_checkpoints_load_weights_only(module, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = checkpoint_of(module, tmp_path)
    raw = torch.load(path, weights_only=True)  # no pickled objects in there
    state = module.load_checkpoint(path)
    # what was a numpy array comes back as one (the RNG state, buffers, statistics)
    assert isinstance(state["rng"]["numpy"][1], np.ndarray) and state["rng"]["numpy"][1].dtype == np.uint32
    assert isinstance(raw["rng"]["numpy"][1], dict)


@pytest.mark.parametrize("module", [pc, pr, prnd, ph], ids=lambda m: m.__name__)
def test_a_checkpoint_with_pickled_objects_is_refused_in_one_line(module, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    path = checkpoint_of(module, tmp_path)
    state = torch.load(path, weights_only=True)
    state["rng"]["numpy"] = np.random.get_state()  # as the older scripts wrote it
    torch.save(state, path)
    argv = (HETERO + ["--map-dir", str(tmp_path / "maps")]) if module is ph else SMALL + EXTRA[module]
    capsys.readouterr()
    assert run_main(module, argv + ["--resume", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds more than tensors" in err[0], err


@pytest.mark.parametrize("module", [pc, pb, pr, prnd, pride, picm, ph], ids=lambda m: m.__name__)
def test_a_resume_refuses_any_other_setup_but_may_change_run_options(module, tmp_path, monkeypatch, capsys):
    """The restored optimizers keep the checkpoint's learning rate, its buffers and trackers the old
    setup: a resume that changes any training option would mix two setups under the new config.json."""
    monkeypatch.chdir(tmp_path)
    path = checkpoint_of(module, tmp_path)
    argv = (HETERO + ["--map-dir", str(tmp_path / "maps")]) if module is ph else SMALL + EXTRA[module]
    capsys.readouterr()
    assert run_main(module, argv + ["--resume", str(path), "--learning-rate", "0.001"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--resume: the checkpoint has" in err[0] and "learning" in err[0], err
    more = ["--total-timesteps", "32" if module is ph else "256", "--progress-interval", "5"]
    assert isinstance(run_main(module, argv + more + ["--resume", str(path)]), dict)


@pytest.mark.parametrize("module,flags", [(pc, ["--beta-schedule", "parametric"]), (pb, ["--anneal-lr"])],
                         ids=["parametric_beta", "anneal_lr"])
def test_a_resume_keeps_the_frame_budget_where_the_run_reads_it(module, flags, tmp_path, monkeypatch, capsys):
    """Eq. 4.7's beta_t and the lr decay read F = --total-timesteps: a new F on resume would jump them."""
    monkeypatch.chdir(tmp_path)
    argv = SMALL + flags
    assert isinstance(run_main(module, argv + ["--run-name", "c", "--save-model"]), dict)
    path = str(tmp_path / "runs" / "c" / "checkpoint.pt")
    capsys.readouterr()
    assert run_main(module, argv + ["--total-timesteps", "256", "--resume", path]) == 2
    assert "total_timesteps" in capsys.readouterr().err
    assert isinstance(run_main(module, argv + ["--progress-interval", "5", "--resume", path]), dict)


@pytest.mark.parametrize("module", [pc, pr], ids=lambda m: m.__name__)
def test_a_resume_drops_the_rows_a_killed_run_logged_after_its_checkpoint(module, tmp_path, monkeypatch):
    """A run killed after its last checkpoint had logged more updates (the last line perhaps half
    written); the resumed run logs them again, so the logs must not hold them twice."""
    import json

    monkeypatch.chdir(tmp_path)
    path = checkpoint_of(module, tmp_path)
    for name in ("metrics", "timing"):
        log = tmp_path / "runs" / "c" / f"{name}.jsonl"
        log.write_text(log.read_text() + json.dumps({"global_step": 192, "stale": 1}) + '\n{"global_st')
    more = SMALL + EXTRA[module] + ["--total-timesteps", "256", "--resume", str(path)]
    assert isinstance(run_main(module, more), dict)
    for name in ("metrics", "timing"):
        rows = [json.loads(line) for line in (tmp_path / "runs" / "c" / f"{name}.jsonl").read_text().splitlines()]
        steps = [r["global_step"] for r in rows if "eval/episodic_return" not in r]
        assert steps == [64, 128, 192, 256] and not any("stale" in r for r in rows), steps


def test_a_resumed_hetero_run_does_not_warm_rnds_statistics_again(tmp_path, monkeypatch):
    """The Eq. 3.7 statistics come back with the checkpoint; random play before the first rollout
    (batches of one frame per game) would add to them again."""
    monkeypatch.chdir(tmp_path)
    path = checkpoint_of(ph, tmp_path)
    seen, observe = [], ph.RNDCuriosity.observe
    monkeypatch.setattr(ph.RNDCuriosity, "observe", lambda self, k, f: (seen.append(len(f)), observe(self, k, f)))
    argv = HETERO + ["--map-dir", str(tmp_path / "maps"), "--total-timesteps", "32"]
    assert isinstance(run_main(ph, argv + ["--resume", str(path)]), dict)
    assert seen and 2 not in seen  # 2 games per agent: a warm-up batch
    seen.clear()
    assert isinstance(run_main(ph, argv + ["--run-name", "fresh"]), dict)
    assert 2 in seen


def rng_now():
    import random
    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state().clone()}


def same_rng(a, b):
    return (a["python"] == b["python"] and torch.equal(a["torch"], b["torch"])
            and all(np.array_equal(x, y) for x, y in zip(a["numpy"], b["numpy"])))


@pytest.mark.parametrize("module", [pc, ph], ids=lambda m: m.__name__)
def test_resume_restores_every_rng_before_training_goes_on(module, tmp_path, monkeypatch):
    """A resumed run draws on from the checkpoint's RNG states (python, numpy, torch), not from
    the freshly seeded ones: restored before the loop starts (the run block does it for every
    MiniGrid script, the hetero script in its train)."""
    monkeypatch.chdir(tmp_path)
    path = checkpoint_of(module, tmp_path)
    saved = module.load_checkpoint(path)["rng"]
    seen = []
    cls = module.Run if module is pc else module.RunLogger  # right after the restore
    real_init = cls.__init__

    def init(self, *a, **k):
        real_init(self, *a, **k)
        seen.append(rng_now())

    monkeypatch.setattr(cls, "__init__", init)
    argv = (HETERO + ["--map-dir", str(tmp_path / "maps"), "--total-timesteps", "32"]) if module is ph else \
        SMALL + EXTRA[module] + ["--total-timesteps", "256"]
    assert isinstance(run_main(module, argv + ["--resume", str(path)]), dict)
    assert same_rng(seen[0], saved)
    # and that is not what seeding alone gives
    torch.manual_seed(1)
    assert not torch.equal(saved["torch"], torch.get_rng_state())


def record_after_run_init(module, monkeypatch, read):
    """A list that gets read(run) once each Run is set up (after a resume's restore)."""
    seen, real_init = [], module.Run.__init__

    def init(self, *a, **k):
        real_init(self, *a, **k)
        seen.append(read(self))

    monkeypatch.setattr(module.Run, "__init__", init)
    return seen


@pytest.mark.parametrize("module", [pc, pr], ids=lambda m: m.__name__)
def test_a_resumed_run_records_no_optimal_crossing_for_one_episode_length(module, tmp_path, monkeypatch):
    """The episodes in flight at the checkpoint are lost, and right after a resume only short ones
    can end: for max_steps steps per env (one whole episode) no frames-to-optimal is recorded."""
    monkeypatch.chdir(tmp_path)
    path = checkpoint_of(module, tmp_path)
    step = module.load_checkpoint(path)["global_step"]
    seen = record_after_run_init(module, monkeypatch, lambda run: run.tracker.hold_until)
    argv = SMALL + EXTRA[module]
    env_id = argv[argv.index("--env") + 1] if "--env" in argv else module.Args().env_id
    assert isinstance(run_main(module, argv + ["--total-timesteps", "256", "--resume", str(path)]), dict)
    assert seen == [step + 2 * module.gym.make(env_id).unwrapped.max_steps]


def test_a_resumed_run_that_had_reached_the_optimal_return_says_so_again(tmp_path, monkeypatch, capsys):
    """run_grid --stop-at-optimal reads the line of the last launch only; and the window's clean
    count starts again at the resume."""
    monkeypatch.chdir(tmp_path)
    path = checkpoint_of(pc, tmp_path)
    state = pc.load_checkpoint(path)
    state["tracker"].update(frames_to_optimal=96, optimal=0.5, clean=7)
    pc.save_checkpoint(str(path), state)
    clean = record_after_run_init(pc, monkeypatch, lambda run: run.tracker.clean)
    # run_grid sends SIGTERM on that line: by then the run's handler must be there to stop it cleanly
    handlers, real_say = [], pc.Run.say_optimal
    monkeypatch.setattr(pc.Run, "say_optimal", lambda self: (handlers.append(signal.getsignal(signal.SIGTERM)),
                                                             real_say(self)))
    capsys.readouterr()
    assert isinstance(run_main(pc, SMALL + ["--total-timesteps", "256", "--resume", str(path)]), dict)
    assert "optimal return 0.5 reached at step 96\n" in capsys.readouterr().out and clean == [0]
    assert handlers and all(getattr(h, "__func__", None) is pc.Run._on_signal for h in handlers), handlers


def same_state(a, b):
    """Nested equality of checkpoint contents (tensors, arrays, NaN-safe floats, lists, dicts)."""
    if isinstance(a, dict):
        return isinstance(b, dict) and set(a) == set(b) and all(same_state(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return isinstance(b, (list, tuple)) and len(a) == len(b) and all(same_state(x, y) for x, y in zip(a, b))
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and torch.equal(a, b)
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
    if isinstance(a, float) and a != a:
        return isinstance(b, float) and b != b
    return a == b


@pytest.mark.parametrize("extra", [["--curiosity-type", "rnd"], ["--curiosity-type", "counts"]], ids=["rnd", "counts"])
def test_hetero_restore_loads_everything_its_checkpoint_holds(extra, tmp_path, monkeypatch):
    """restore() then checkpoint_state() gives the checkpoint back: every network, optimiser,
    normaliser, tracker, the counts or RND, the figure maps and the RNGs are restored."""
    import types

    monkeypatch.chdir(tmp_path)
    argv = HETERO + ["--map-dir", str(tmp_path / "maps"), "--max-episode-steps", "4"] + extra  # games end
    assert isinstance(run_main(ph, argv + ["--run-name", "c", "--save-model"]), dict)
    path = tmp_path / "runs" / "c" / "checkpoint.pt"
    checked = []
    real = ph.restore

    def restore_then_compare(ckpt, saved):
        out = real(ckpt, saved)
        again = ph.checkpoint_state(types.SimpleNamespace(**ckpt["args"]), ckpt["update"], ckpt["global_step"], saved)
        # everything train hands over is in the checkpoint (so the round trip below covers it all)
        assert set(again) == set(saved) | {"args", "update", "global_step", "rng"}
        # and inside them: every list of state RND keeps (its predictors, optimisers, input statistics),
        # and the return normaliser's state (gamma comes from the options)
        if saved["rnd"] is not None:
            lists = {name for name, v in vars(saved["rnd"]).items() if isinstance(v, list)}
            assert set(again["rnd"]) == lists == {"models", "optimizers", "norms"}
        assert all(set(s) == set(vars(n)) - {"gamma"} for s, n in zip(again["int_norm"], saved["int_norm"]))
        checked.append(same_state(ph._from_safe(ph._to_safe(again)), ckpt))
        return out

    monkeypatch.setattr(ph, "restore", restore_then_compare)
    assert isinstance(run_main(ph, argv + ["--total-timesteps", "32", "--resume", str(path)]), dict)
    assert checked == [True]


def as_if_saved_on_cuda(path):
    """Rewrites a checkpoint's storage locations from cpu to cuda, as a GPU run writes them."""
    import zipfile

    with zipfile.ZipFile(path) as z:
        files = {name: z.read(name) for name in z.namelist()}
    pkl = next(name for name in files if name.endswith("data.pkl"))
    assert b"X\x03\x00\x00\x00cpu" in files[pkl]
    files[pkl] = files[pkl].replace(b"X\x03\x00\x00\x00cpu", b"X\x04\x00\x00\x00cuda")
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as z:
        for name, data in files.items():
            z.writestr(name, data)


@pytest.mark.parametrize("module", [pc, ph], ids=lambda m: m.__name__)
def test_a_checkpoint_written_on_a_gpu_resumes_on_a_cpu(module, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = checkpoint_of(module, tmp_path)
    as_if_saved_on_cuda(path)
    with pytest.raises(RuntimeError):  # what the rewrite does to a plain load on a CPU-only machine
        torch.load(path, weights_only=True)
    state = module.load_checkpoint(path)
    assert state["global_step"] > 0


def test_a_resumed_finished_run_logs_one_evaluation(tmp_path, monkeypatch):
    """The evaluation rows are written at the last checkpoint's step; a resume drops them (the run
    evaluates again when it ends), so the logs hold one per finished run, not one per launch."""
    import json

    monkeypatch.chdir(tmp_path)
    argv = SMALL + ["--run-name", "c", "--save-model", "--eval-episodes", "2"]
    run_main(pc, argv)
    run_main(pc, argv + ["--total-timesteps", "256", "--resume", str(tmp_path / "runs" / "c" / "checkpoint.pt")])
    for name in ("metrics", "timing"):
        rows = [json.loads(line) for line in (tmp_path / "runs" / "c" / f"{name}.jsonl").read_text().splitlines()]
        assert [r["global_step"] for r in rows] == [64, 128, 192, 256, 256][:len(rows)] and len(rows) >= 4, rows
    metrics = [json.loads(line) for line in (tmp_path / "runs" / "c" / "metrics.jsonl").read_text().splitlines()]
    assert [r["global_step"] for r in metrics if "eval/episodic_return" in r] == [256]


@pytest.mark.parametrize("content", [b"", b"not a checkpoint\n", b"PK\x03\x04 cut short"],
                         ids=["empty", "text", "damaged"])
def test_a_resume_from_a_file_that_is_no_checkpoint_is_one_line(content, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "bad.pt").write_bytes(content)
    capsys.readouterr()
    assert run_main(pc, SMALL + ["--resume", str(tmp_path / "bad.pt")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--resume" in err[0] and "not a checkpoint" in err[0], err


@pytest.mark.parametrize("module", [prnd, ph], ids=lambda m: m.__name__)
def test_a_resume_from_another_scripts_checkpoint_is_one_line(module, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    path = checkpoint_of(pc, tmp_path)
    argv = (HETERO + ["--map-dir", str(tmp_path / "maps")]) if module is ph else SMALL + ["--beta", "0.005"]
    capsys.readouterr()
    assert run_main(module, argv + ["--resume", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "another script" in err[0], err


@pytest.mark.parametrize("module", [pc, ph], ids=lambda m: m.__name__)
def test_a_checkpoint_without_a_newer_run_option_resumes(module, tmp_path, monkeypatch, capsys):
    # a run option added since the checkpoint was written (e.g. the hetero script's --critic-thread)
    # takes this launch's value; an option of the run's setup missing means another script or version
    monkeypatch.chdir(tmp_path)
    path = checkpoint_of(module, tmp_path)
    argv = (HETERO + ["--map-dir", str(tmp_path / "maps")]) if module is ph else SMALL + EXTRA[module]
    budget = ["--total-timesteps", "32" if module is ph else "256"]
    for missing in ("torch_threads", "learning_rate"):
        state = torch.load(path, weights_only=True)
        del state["args"][missing]
        torch.save(state, tmp_path / f"no_{missing}.pt")
    capsys.readouterr()
    assert run_main(module, argv + ["--resume", str(tmp_path / "no_learning_rate.pt")] + budget) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "another script, or another version" in err[0], err
    summary = run_main(module, argv + ["--resume", str(tmp_path / "no_torch_threads.pt")] + budget)
    assert isinstance(summary, dict) and summary["global_step"] == int(budget[1])


@pytest.mark.parametrize("module", [pc, ph], ids=lambda m: m.__name__)
def test_a_sigterm_while_the_summary_is_written_does_not_kill_the_run(module, tmp_path, monkeypatch):
    """run_grid --stop-at-optimal signals a run when it reads the optimal line, which can be during
    the run's last steps: the run's own handler must still be in place then (the default kills)."""
    import json

    monkeypatch.chdir(tmp_path)
    handlers = []
    real_dump = json.dump

    def dump(obj, f, **kw):  # summary.json is written with json.dump
        if isinstance(obj, dict) and "interrupted" in obj:
            handlers.append(signal.getsignal(signal.SIGTERM))
        return real_dump(obj, f, **kw)

    monkeypatch.setattr(module.json, "dump", dump)
    before = signal.getsignal(signal.SIGTERM)
    argv = (HETERO + ["--map-dir", str(tmp_path / "maps")]) if module is ph else SMALL
    assert isinstance(run_main(module, argv + ["--run-name", "s"]), dict)
    assert handlers and all(h is not before and callable(h) and h is not signal.SIG_DFL for h in handlers)
    assert signal.getsignal(signal.SIGTERM) is before  # put back when the run is over


def test_a_stop_before_the_first_update_leaves_a_checkpoint(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(pc.Run, "say_optimal", lambda run: setattr(run, "stop", True))  # the end of Run()
    summary = run_main(pc, SMALL + ["--run-name", "c", "--save-model"])
    assert summary["interrupted"] is True and summary["updates"] == 0
    assert (tmp_path / "runs" / "c" / "checkpoint.pt").is_file()


def test_a_stop_in_the_last_update_leaves_a_finished_run(tmp_path, monkeypatch):
    """Ctrl-C or run_grid's SIGTERM during the last update: every update was done, so the run is
    finished (evaluated, not 'interrupted', which would have it resumed for nothing)."""
    monkeypatch.chdir(tmp_path)
    real_log = pc.Run.log

    def log(run, global_step, update, num_updates, metrics):
        if update == num_updates:
            run.stop = True
        return real_log(run, global_step, update, num_updates, metrics)

    monkeypatch.setattr(pc.Run, "log", log)
    summary = run_main(pc, SMALL + ["--run-name", "c", "--eval-episodes", "2"])
    assert summary["interrupted"] is False and summary["updates"] == 2 and summary["eval/episodes"] == 2


def test_a_hetero_stop_in_the_last_update_leaves_a_finished_run(tmp_path, monkeypatch):
    """As above for the ViZDoom script, whose budget is episodes or steps: a SIGTERM during the
    update that ends the budget leaves a finished run, not one to resume for nothing."""
    monkeypatch.chdir(tmp_path)
    real_log = ph.RunLogger.log

    def log(logger, global_step, update, metrics):
        os.kill(os.getpid(), signal.SIGTERM)  # the script's own handler sets its stop flag
        return real_log(logger, global_step, update, metrics)

    monkeypatch.setattr(ph.RunLogger, "log", log)
    argv = HETERO + ["--map-dir", str(tmp_path / "maps")]
    last = run_main(ph, argv + ["--run-name", "last"])  # 16 steps: one update
    assert last["interrupted"] is False and last["updates"] == 1
    first = run_main(ph, argv + ["--run-name", "first", "--total-timesteps", "32"])  # one update of two
    assert first["interrupted"] is True and first["updates"] == 1


def test_a_resumed_hetero_run_gives_its_games_new_seeds(tmp_path, monkeypatch):
    """The games are seeded once, when the run starts: a resume that seeded them as the first launch
    did would replay that launch's spawns (--spawn dense draws them in the game) all over again."""
    import shutil

    monkeypatch.chdir(tmp_path)
    seeds = []
    real_reset = ph.MyWayHome.reset

    def reset(env, *, seed=None, options=None):
        if seed is not None:
            seeds[-1].append(int(seed))
        return real_reset(env, seed=seed, options=options)

    monkeypatch.setattr(ph.MyWayHome, "reset", reset)
    argv = HETERO + ["--map-dir", str(tmp_path / "maps"), "--spawn", "dense", "--obs-norm-init-steps", "0"]
    seeds.append([])
    assert isinstance(run_main(ph, argv + ["--run-name", "d", "--save-model"]), dict)
    shutil.copytree("runs/d", "runs/e")  # the same checkpoint twice
    for run in ("d", "e"):
        seeds.append([])
        more = ["--resume", f"runs/{run}/checkpoint.pt", "--total-timesteps", "32"]
        assert isinstance(run_main(ph, argv + more), dict)
    first, resumed, again = seeds
    assert len(first) == len(resumed) == 4 and not set(first) & set(resumed), seeds
    assert resumed == again  # and a resume is still reproducible


def test_a_checkpoint_carries_the_cuda_rng_where_there_is_one(tmp_path, monkeypatch):
    """On a GPU the actions are sampled with CUDA's generator: a resume that did not restore it
    would sample other actions than the uninterrupted run. A CPU run neither saves nor touches it
    (a busy or exclusive GPU must not fail it). CUDA faked here: no GPU on this machine."""
    monkeypatch.chdir(tmp_path)
    restored, on_gpu = [], []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_initialized", lambda: bool(on_gpu))

    def get_rng_state():
        assert on_gpu, "a CPU run read CUDA's RNG"
        return torch.tensor([7, 8, 9], dtype=torch.uint8)

    monkeypatch.setattr(torch.cuda, "get_rng_state", get_rng_state)
    monkeypatch.setattr(torch.cuda, "set_rng_state", restored.append)
    assert isinstance(run_main(pc, SMALL + ["--run-name", "cpu", "--save-model", "--no-cuda"]), dict)
    assert "cuda" not in pc.load_checkpoint("runs/cpu/checkpoint.pt")["rng"]
    on_gpu.append(True)  # as if the run had used the GPU (it runs on the CPU: seeded_device faked)
    real_device = pc.seeded_device
    monkeypatch.setattr(pc, "seeded_device", lambda args: (real_device(args), torch.device("cpu"))[1])
    assert isinstance(run_main(pc, SMALL + ["--run-name", "c", "--save-model"]), dict)
    assert pc.load_checkpoint("runs/c/checkpoint.pt")["rng"]["cuda"].tolist() == [7, 8, 9]
    more = ["--resume", "runs/c/checkpoint.pt", "--total-timesteps", "256"]
    assert isinstance(run_main(pc, SMALL + more), dict)
    assert len(restored) == 1 and restored[0].tolist() == [7, 8, 9]


LEARNED = {  # what each script's checkpoint must hold, and a resume put back: everything the run learned
    pc: {"agent", "optimizer", "counts", "adaptive"},
    pb: {"agent", "optimizer", "counts"},
    pr: {"agent", "optimizer", "bc_optimizer", "counts", "buffer", "bc_schedule", "totals"},
    prnd: {"agent", "optimizer", "rnd", "rnd_optimizer", "obs_rms", "return_norm", "adaptive"},
    pride: {"agent", "optimizer", "dynamics", "im_optimizer", "return_norm", "adaptive"},
    picm: {"agent", "optimizer", "dynamics", "im_optimizer", "return_norm"},
}


def same(a, b):
    """Equal as saved state: tensors and arrays by value, containers item by item."""
    if isinstance(a, (torch.Tensor, np.ndarray)) or isinstance(b, (torch.Tensor, np.ndarray)):
        a, b = (x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x) for x in (a, b))
        return a.shape == b.shape and np.array_equal(a, b)
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    return a == b


LEARNING = {  # flags under which every part in LEARNED changes in two updates (the defaults leave some fixed)
    pc: ["--beta-schedule", "adaptive"], pb: [], pr: ["--bc-schedule", "ratio", "--bc-ratio", "3:1", "--total-timesteps", "640"],
    prnd: ["--beta-schedule", "adaptive"], pride: ["--beta-schedule", "adaptive", "--int-reward-norm"],
    picm: ["--int-reward-norm"],
}


@pytest.mark.parametrize("module", [pc, pb, pr, prnd, pride, picm], ids=lambda m: m.__name__)
def test_a_resume_puts_back_everything_the_run_learned(module, tmp_path, monkeypatch):
    """The networks, their optimizers and every count, buffer and statistic: a resume that dropped
    one would go on training from scratch in that part while its logs read as one run."""
    import copy

    monkeypatch.chdir(tmp_path)
    seen = []  # each launch's parts as Run holds them once it is built (after a resume's restore)
    real_init = module.Run.__init__

    def init(run, args, run_dir, ckpt_, **state):
        real_init(run, args, run_dir, ckpt_, **state)
        seen.append({k: copy.deepcopy(v.state_dict() if hasattr(v, "state_dict") else v) for k, v in state.items()})
        run.stop = run.stop or ckpt_ is not None  # a resume: stop before any update changes them

    monkeypatch.setattr(module.Run, "__init__", init)
    argv = SMALL + EXTRA[module] + LEARNING[module]
    assert isinstance(run_main(module, argv + ["--run-name", "c", "--save-model"]), dict)
    ckpt = module.load_checkpoint("runs/c/checkpoint.pt")
    assert LEARNED[module] <= set(ckpt), LEARNED[module] - set(ckpt)
    assert isinstance(run_main(module, argv + ["--resume", "runs/c/checkpoint.pt", "--total-timesteps", "256"]), dict)
    fresh, restored = seen
    for name in LEARNED[module]:
        assert not same(fresh[name], ckpt[name]), f"{name} did not change in training: the test cannot see it"
        assert same(restored[name], ckpt[name]), name


def test_the_summary_reports_the_trackers_frames_to_optimal_and_to_95(tmp_path, monkeypatch):
    """The headline figures of Tables 4.2-4.5 travel from the tracker to summary.json under their
    own names (the shared run block; one script stands for its six copies)."""
    monkeypatch.chdir(tmp_path)
    real_add = pc.OptimalTracker.add

    def add(tracker, ret, length, global_step):
        real_add(tracker, ret, length, global_step)
        tracker.frames_to_95, tracker.frames_to_optimal = 95, 100  # as if reached, distinct values

    monkeypatch.setattr(pc.OptimalTracker, "add", add)
    summary = run_main(pc, SMALL + ["--env", "MiniGrid-Empty-5x5-v0", "--run-name", "s"])
    assert summary["episodes"] > 0
    assert (summary["frames_to_optimal"], summary["frames_to_95_optimal"]) == (100, 95)


@pytest.mark.parametrize("module", [pc, pb, pr, prnd, pride, picm], ids=lambda m: m.__name__)
def test_anneal_lr_decays_the_learning_rate_linearly_in_every_script(module, tmp_path, monkeypatch):
    """--anneal-lr: update u of U runs at lr (1 - (u - 1) / U), as CleanRL's ppo.py."""
    import json

    monkeypatch.chdir(tmp_path)
    argv = SMALL + EXTRA[module] + ["--run-name", "lr", "--anneal-lr", "--learning-rate", "0.001"]
    assert isinstance(run_main(module, argv), dict)
    rows = [json.loads(line) for line in open(tmp_path / "runs" / "lr" / "metrics.jsonl")]
    U = len(rows)
    assert U == 2 and [r["charts/learning_rate"] for r in rows] == pytest.approx([0.001 * (1 - u / U) for u in range(U)])


@pytest.mark.parametrize("module", [pb, pr], ids=lambda m: m.__name__)
def test_evaluation_plays_new_levels_not_the_k_training_ones(module):
    """--num-levels K (Fig. 5.10): the final evaluation measures generalisation, on levels never trained on."""
    args = module.Args(num_levels=3, seed=5)
    assert module.eval_args(args).num_levels == 0 and args.num_levels == 3
    assert {k: v for k, v in vars(module.eval_args(args)).items() if k != "num_levels"} == \
        {k: v for k, v in vars(args).items() if k != "num_levels"}


@pytest.mark.parametrize("module", [pc, prnd, pride], ids=lambda m: m.__name__)
def test_an_ngu_run_is_evaluated_with_its_exploiting_beta_0(module, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    inputs, evaluating = [], []
    real_forward, real_evaluate = module.Agent.forward, module.evaluate

    def forward(agent, obs, extra=None):
        if evaluating:
            inputs.append(extra.clone())
        return real_forward(agent, obs, extra)

    def evaluate(*a, **k):
        evaluating.append(True)
        return real_evaluate(*a, **k)

    monkeypatch.setattr(module.Agent, "forward", forward)
    monkeypatch.setattr(module, "evaluate", evaluate)
    argv = SMALL + EXTRA[module] + ["--run-name", "e", "--beta-schedule", "ngu", "--eval-episodes", "2"]
    assert run_main(module, argv)["eval/episodes"] == 2
    assert inputs and all(x.shape[1] == 1 and (x == 0).all() for x in inputs)


@pytest.mark.parametrize("module", [pc, pb, pr, prnd, pride, picm], ids=lambda m: m.__name__)
def test_a_resume_and_the_evaluation_play_levels_apart_from_the_first_launchs(module, tmp_path, monkeypatch):
    """The envs are seeded once per launch: a resume seeded as the first launch would replay its
    levels, and an evaluation seeded as training would measure on training's first levels."""
    monkeypatch.chdir(tmp_path)
    calls = []
    real = module.env_seeds

    def env_seeds(seed, num_envs, offset=0):
        calls.append((seed, offset))
        return real(seed, num_envs, offset)

    monkeypatch.setattr(module, "env_seeds", env_seeds)
    path = checkpoint_of(module, tmp_path)  # 2 updates
    first = list(calls)
    calls.clear()
    argv = SMALL + EXTRA[module] + ["--resume", str(path), "--total-timesteps", "256", "--eval-episodes", "2"]
    assert isinstance(run_main(module, argv), dict)
    assert first[-1] == (1, 0) and (1, 7919 * 2) in calls, (first, calls)  # training: seed 1, new levels
    assert (1 + 1_000_000, 0) in calls  # evaluation
