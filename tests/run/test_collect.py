"""The collection procedure and ``python -m run.collect`` on the simulated cell."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ka.dataset import TrialJournal, load_dataset
from ka.features import liquid_feature
from run import collect
from run.collect import StackingTask, TrialTask, benchmark_tasks, main, parse_args


def test_benchmark_plan_is_the_papers_protocol():
    from sim.liquids import TEST_SAUCES, TRAIN_SAUCES, WATERY_SAUCES

    tasks = benchmark_tasks([s.name for s in TRAIN_SAUCES], [s.name for s in TEST_SAUCES], WATERY_SAUCES)
    trials = [t for t in tasks if isinstance(t, TrialTask)]
    stacking = [t for t in tasks if isinstance(t, StackingTask)]
    train = [t for t in trials if t.split == "train"]
    assert len(train) == 420  # 20 liquids x 21 fills
    assert min(t.fill_ml for t in train) == 130.0 and max(t.fill_ml for t in train) == 500.0
    assert len([t for t in trials if t.split == "test"]) == 20  # 5 x 4 fills
    assert len({t.id for t in trials}) == len(trials)
    assert sorted(t.liquid for t in stacking if t.split == "train") == sorted(
        s.name for s in TRAIN_SAUCES if s.name not in WATERY_SAUCES
    )
    assert len([t for t in stacking if t.split == "train"]) == 14
    assert all(
        len(t.volume_per_length_ml_cm) == 12
        and t.volume_per_length_ml_cm[0] == 0.08
        and t.volume_per_length_ml_cm[-1] == 0.5
        for t in stacking
    )


def test_stream_motion_follows_q_over_lambda():
    t = np.arange(0.0, 17.05, 0.05)
    q = np.where(t < 0.5, 0.0, 1.0)  # 1 ml/s once it starts
    motion, t_start, t_stop = collect.stream_motion(t, q, 0.25, 68.0, (0.0, 2.0, 17.0), (64.0, 51.0, 48.0))
    # It waits for the flow, then moves at q/lambda = 1/0.25 cm/s = 40 mm/s for 100 mm.
    assert 0.5 < t_start < 0.6
    moving = (motion.t_s > t_start + 0.1) & (motion.t_s < t_stop - 0.1)
    speed = np.diff(motion.x_mm) / np.diff(motion.t_s)
    assert np.allclose(speed[moving[:-1]], 40.0, rtol=1e-6)
    assert motion.x_mm[-1] == pytest.approx(100.0)
    assert t_stop == pytest.approx(t_start + 2.5, abs=0.06)
    # The fingers open after the stop.
    assert motion.gripper_mm[-1] == 68.0


def _run(tmp_path, *extra):
    out = tmp_path / "mini.h5"
    args = parse_args(
        [
            "--sim",
            "--out",
            str(out),
            "--quick",
            "--jobs",
            "1",
            "--figure",
            "none",
            "--liquids",
            "maple_syrup,ketchup",
            *extra,
        ]
    )
    return out, main(args)


def test_collect_writes_a_contract_dataset(tmp_path):
    out, rc = _run(tmp_path)
    assert rc == 0
    ds = load_dataset(out)
    assert set(ds.liquids) == {"maple_syrup", "ketchup"}
    assert ds.liquids["maple_syrup"].split == "test" and ds.liquids["ketchup"].split == "train"
    assert len(ds.trials) == 3 + 2  # quick: 3 train fills, 2 test fills
    for liquid in ds.liquids.values():
        st = liquid.stacking
        assert st is not None and st.thickness_mm.size >= 4
        # Labelled widths grow with the measured volume per length.
        order = np.argsort(st.volume_per_length_ml_cm)
        assert np.corrcoef(st.volume_per_length_ml_cm[order], st.thickness_mm[order])[0, 1] > 0.9
    for trial in ds.trials.values():
        assert liquid_feature(trial.explore.t_s, trial.explore.torque_nm, trial.total_mass_g).shape == (33,)
        assert trial.squeeze.scale_mass_g[-1] > 0.5  # something flowed onto the scale


def test_collect_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "mini.h5"
    out.write_bytes(b"precious")
    rc = main(parse_args(["--sim", "--out", str(out), "--quick", "--jobs", "1", "--figure", "none"]))
    assert rc == 2
    assert out.read_bytes() == b"precious"
    assert "exists; pass --overwrite" in capsys.readouterr().err


def test_collect_in_another_world_records_its_physics_and_shelf(tmp_path):
    from sim.world import world_of_source

    out = tmp_path / "meniscus.h5"
    argv = ["--sim", "--world", "meniscus", "--out", str(out), "--quick", "--jobs", "1", "--figure", "none"]
    assert main(parse_args([*argv, "--liquids", "ketchup,hot_fudge"])) == 0
    ds = load_dataset(out)
    assert world_of_source(ds.source) == "meniscus" and ds.source.startswith("simulated cell seed 0 world meniscus")
    assert ds.liquids["hot_fudge"].split == "test" and ds.liquids["ketchup"].split == "train"
    # The same bottle in the reference world explores differently: the world's physics ran.
    ref_out, rc = _run(tmp_path, "--overwrite")
    assert rc == 0
    ref = load_dataset(ref_out)
    (ketchup,) = [t for t in ds.trials.values() if t.liquid == "ketchup" and t.fill_ml == 130.0]
    (ketchup_ref,) = [t for t in ref.trials.values() if t.liquid == "ketchup" and t.fill_ml == 130.0]
    assert np.max(np.abs(ketchup.explore.torque_nm - ketchup_ref.explore.torque_nm)) > 0.01


def test_a_world_needs_the_simulated_cell_and_a_known_name(tmp_path, capsys):
    out = tmp_path / "x.h5"
    rc = main(parse_args(["--cell-driver", "run.cells:sim_cell", "--world", "meniscus", "--out", str(out)]))
    assert rc == 2 and "--world chooses the simulated cell's physics; use it with --sim" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        parse_args(["--sim", "--world", "mars", "--out", str(out)])
    assert exc.value.code == 2 and "invalid choice: 'mars'" in capsys.readouterr().err
    assert not out.exists()


def test_collect_rejects_unknown_liquid(tmp_path, capsys):
    rc = main(parse_args(["--sim", "--out", str(tmp_path / "x.h5"), "--liquids", "mayo"]))
    assert rc == 2
    assert "unknown liquid(s) mayo" in capsys.readouterr().err
    assert not (tmp_path / "x.h5").exists()


def test_interrupted_collection_resumes_without_loss(tmp_path, monkeypatch):
    # Interrupt after the second recorded task, as Ctrl-C would.
    real_record = TrialJournal.record
    calls = {"n": 0}

    def flaky_record(self, **kw):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real_record(self, **kw)

    monkeypatch.setattr(TrialJournal, "record", flaky_record)
    out, rc = _run(tmp_path)
    assert rc == 130 and not out.exists()
    partial = TrialJournal(out, *_cell_args())
    kept = partial.done_ids()
    assert len(kept) == 2
    kept_torque = {i: p for i, p in _trial_arrays(partial).items()}

    monkeypatch.setattr(TrialJournal, "record", real_record)
    out, rc = _run(tmp_path)
    assert rc == 0
    ds = load_dataset(out)
    assert kept <= set(ds.trials) and len(ds.trials) == 5
    for trial_id, torque in kept_torque.items():  # the recorded trials are untouched
        np.testing.assert_array_equal(ds.trials[trial_id].explore.torque_nm, torque)
    assert not (tmp_path / "mini.h5.partial").exists()


def _cell_args():
    from sim.cell import SimCell

    cell = SimCell(seed=0)
    return cell.bottle, cell.squeeze_profile, "simulated cell seed 0 (quick)"


def _trial_arrays(journal: TrialJournal) -> dict[str, np.ndarray]:
    return {
        trial_id: trial.explore.torque_nm
        for _, part in journal._load_parts()
        for trial_id, trial in part.trials.items()
    }


# -- bad options: refused by the parser (exit 2), before any journal exists -----------------


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--jobs", "0"], "argument --jobs: '0' is not a whole number >= 1; give how many cells run at once, e.g. 2"),
        (["--jobs", "-3"], "argument --jobs: '-3' is not a whole number >= 1"),
        (["--jobs", "two"], "argument --jobs: 'two' is not a whole number >= 1"),
        (["--seed", "-1"], "argument --seed: '-1' is not a whole number >= 0; give a seed such as 0 or 7"),
        (["--liquids", ","], "argument --liquids: ',' names no liquid; give comma-separated names, e.g. ketchup,honey"),
        (["--liquids", " , "], "argument --liquids: ' , ' names no liquid"),
    ],
)
def test_bad_options_are_refused_at_parse_time(tmp_path, capsys, argv, message):
    out = tmp_path / "x.h5"
    with pytest.raises(SystemExit) as exc:
        parse_args(["--sim", "--out", str(out), *argv])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []  # no journal, no dataset


# -- a resume must be the same collection (case 7) ------------------------------------------


def _interrupt_after_two_tasks(tmp_path: Path) -> Path:
    """Collect the mini dataset until Ctrl-C after its second task; the journal folder."""
    real_record = TrialJournal.record
    calls = {"n": 0}

    def flaky_record(self, **kw):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real_record(self, **kw)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(TrialJournal, "record", flaky_record)
        out, rc = _run(tmp_path)
    assert rc == 130
    return Path(f"{out}.partial")


@pytest.fixture(scope="module")
def interrupted_journal(tmp_path_factory) -> Path:
    return _interrupt_after_two_tasks(tmp_path_factory.mktemp("interrupted"))


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


@pytest.mark.parametrize(
    ("extra", "was", "now"),
    [
        (["--seed", "1"], "--seed 0", "--seed 1"),
        (["--liquids", "ketchup"], "--liquids ketchup,maple_syrup", "--liquids ketchup"),
    ],
)
def test_a_resume_with_other_options_is_refused_at_the_start(
    tmp_path, capsys, monkeypatch, interrupted_journal, extra, was, now
):
    partial = tmp_path / "mini.h5.partial"
    shutil.copytree(interrupted_journal, partial)
    before = _snapshot(partial)
    monkeypatch.setattr(collect, "_results", lambda *a: pytest.fail("collected although the options differ"))
    out, rc = _run(tmp_path, *extra)
    assert rc == 2
    err = capsys.readouterr().err
    assert err == (
        f"error: {partial} was collected with {was}, but this command has {now}; run it again with {was} "
        f"to finish that collection, or choose a new --out\n"
    )
    assert _snapshot(partial) == before and not out.exists()  # the journal untouched, nothing written


def test_a_resume_without_quick_names_it(tmp_path, capsys, interrupted_journal):
    partial = tmp_path / "mini.h5.partial"
    shutil.copytree(interrupted_journal, partial)
    before = _snapshot(partial)
    out = tmp_path / "mini.h5"
    argv = ["--sim", "--out", str(out), "--jobs", "1", "--figure", "none", "--liquids", "maple_syrup,ketchup"]
    assert main(parse_args(argv)) == 2
    assert "was collected with --quick, but this command has no --quick; run it again with --quick" in (
        capsys.readouterr().err
    )
    assert _snapshot(partial) == before and not out.exists()


def test_after_a_refused_resume_the_original_command_finishes(tmp_path, interrupted_journal):
    partial = tmp_path / "mini.h5.partial"
    shutil.copytree(interrupted_journal, partial)
    kept = TrialJournal(tmp_path / "mini.h5", *_cell_args()).done_ids()
    assert len(kept) == 2
    assert _run(tmp_path, "--seed", "1")[1] == 2
    out, rc = _run(tmp_path)
    assert rc == 0
    ds = load_dataset(out)
    assert kept <= set(ds.trials) and len(ds.trials) == 5
    assert not partial.exists()


def test_a_journal_without_recorded_options_is_checked_by_its_source(tmp_path, capsys, interrupted_journal):
    # A journal written before the options were recorded: its source says seed 0 (quick).
    partial = tmp_path / "mini.h5.partial"
    shutil.copytree(interrupted_journal, partial)
    (partial / collect.OPTIONS_FILE).unlink()
    assert _run(tmp_path, "--seed", "3")[1] == 2
    assert capsys.readouterr().err == (
        f"error: {partial} was collected as 'simulated cell seed 0 (quick)', but this command collects "
        f"'simulated cell seed 3 (quick)'; run it again with that collection's options to finish it, "
        f"or choose a new --out\n"
    )
    assert not (partial / collect.OPTIONS_FILE).exists()


# -- Ctrl-C (case 16) ----------------------------------------------------------------------


def test_pool_workers_ignore_sigint_and_the_parent_keeps_its_handler():
    handler = signal.getsignal(signal.SIGINT)
    with collect.worker_pool(1, seed=0) as pool:
        assert signal.getsignal(signal.SIGINT) is handler
        assert pool.apply(signal.getsignal, (signal.SIGINT,)) == signal.SIG_IGN


class _DropsCtrlC:
    """An object whose finaliser takes a Ctrl-C: Python prints and drops the KeyboardInterrupt."""

    def __del__(self):
        signal.raise_signal(signal.SIGINT)


@pytest.fixture
def python_sigint(monkeypatch):
    """Python's own SIGINT handler, as in a terminal's foreground job (a background job
    starts with SIGINT ignored); yields the exceptions Python drops ("Exception ignored in")."""
    dropped: list = []
    monkeypatch.setattr(sys, "unraisablehook", dropped.append)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield dropped
    signal.signal(signal.SIGINT, previous)


class _RaisesInDel:
    def __del__(self):
        raise ValueError("a finaliser's own error")


def test_a_ctrl_c_dropped_in_a_finaliser_is_remembered_and_not_printed(python_sigint):
    """The KeyboardInterrupt Python drops in a finaliser is remembered, not handed to the
    unraisable hook (which would print "Exception ignored in ..." and a traceback on the
    one-line exit); a finaliser's other errors still are, and the hook is restored after."""
    with collect.ctrl_c_remembered() as pressed:
        assert not pressed()
        _DropsCtrlC()  # collected at once: its KeyboardInterrupt never reaches this frame
        assert pressed()
        _RaisesInDel()
    assert [type(u.exc_value) for u in python_sigint] == [ValueError]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    _DropsCtrlC()  # outside the block: Python's own handling again
    assert [type(u.exc_value) for u in python_sigint] == [ValueError, KeyboardInterrupt]


def test_a_background_job_keeps_ignoring_ctrl_c():
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with collect.ctrl_c_remembered() as pressed:
            assert signal.getsignal(signal.SIGINT) == signal.SIG_IGN
            signal.raise_signal(signal.SIGINT)
            assert not pressed()
    finally:
        signal.signal(signal.SIGINT, previous)


def test_a_collection_stops_at_the_next_trial_when_its_ctrl_c_was_dropped(tmp_path, monkeypatch, python_sigint):
    real_record = TrialJournal.record
    calls = {"n": 0}

    def record_then_ctrl_c(self, **kw):
        calls["n"] += 1
        real_record(self, **kw)
        if calls["n"] == 2:
            _DropsCtrlC()

    monkeypatch.setattr(TrialJournal, "record", record_then_ctrl_c)
    out, rc = _run(tmp_path)
    assert python_sigint == []  # dropped in the finaliser, remembered, not printed
    assert rc == 130 and not out.exists()
    assert calls["n"] == 2  # no trial collected after it
    assert len(TrialJournal(out, *_cell_args()).done_ids()) == 2


def _children(pid: int) -> list[str]:
    """The child processes of ``pid``, started from any of its threads."""
    found: list[str] = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            found += (task / "children").read_text().split()
        except OSError:
            continue
    return found


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="finds the worker processes in /proc (Linux)")
def test_ctrl_c_with_workers_prints_one_line_and_no_traceback(tmp_path):
    # Ctrl-C sends SIGINT to the whole process group: the workers too, while they start
    # (where a traceback used to come from the spawn bootstrap) or while they collect. The
    # full protocol of two liquids (25 tasks), so that the collection is still running when
    # the signal comes on a loaded machine.
    out = tmp_path / "mini.h5"
    argv = [
        "--sim",
        "--jobs",
        "2",
        "--figure",
        "none",
        "--liquids",
        "maple_syrup,ketchup",
        "--out",
        str(out),
    ]
    root = Path(__file__).resolve().parents[2]
    # A terminal's job takes Ctrl-C; a shell's background job (a CI runner's `cmd &`)
    # inherits SIGINT ignored, and Python then never installs its handler. So the child is
    # started while this process handles SIGINT (a handler is reset to the default at exec,
    # an ignored signal stays ignored), not by a preexec_fn: that runs Python in a fork of
    # this process, whose JAX threads make a fork unsafe.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", "run.collect", *argv],
            cwd=root,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,  # its own process group, as a terminal's foreground job
        )
    finally:
        signal.signal(signal.SIGINT, previous)
    deadline = time.monotonic() + 60.0
    while len(_children(proc.pid)) < 2 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    # The workers are starting up; the parent handles SIGINT again once the pool is made (it
    # ignores it while it starts them, run.collect.worker_pool): a loaded machine (CI, under
    # xdist, its workers importing NumPy and SciPy) needs far longer than an idle one.
    time.sleep(3.0)
    running = proc.poll() is None
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, f"exit {proc.returncode}, running when signalled: {running}; stderr: {err[-2000:]}"
    assert "Traceback" not in err and "KeyboardInterrupt" not in err and "Error" not in err
    lines = [line for line in err.replace("\r", "\n").splitlines() if line.strip() and not line.startswith("collect:")]
    assert lines == [
        f"interrupted: the trials collected so far are kept in {out}.partial; run the same command again to resume"
    ]
    assert not out.exists()
