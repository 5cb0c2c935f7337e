"""Checkpoint and resume (pipeline/checkpoint.py, pipeline/study.run_dem): a run stopped at a
checkpoint and resumed ends with exactly the accounting and the particle states of the same run
done in one go (same seed): the checkpoint holds the whole engine state, contact history included."""

import os
import shutil
import signal
import subprocess
import sys
import time

import pandas as pd
import pytest


def _setup(tmp_path, shaped=False, duration=0.08):
    import yaml

    from pipeline import study as S
    from pipeline.config import load_yaml
    from tiny_study import shaped_config, write_tiny

    path = write_tiny(tmp_path, duration=duration, checkpoint_interval=0.02)
    if shaped:   # root clumps, bonded fibres, feed batches every 0.02 s (one due at the stop)
        path.write_text(yaml.safe_dump(shaped_config(duration=duration, checkpoint_interval=0.02),
                                       sort_keys=False))
    cfg = load_yaml(path)
    spec = S.parse_stage2(cfg, tmp_path)
    m = S.run_motion(S.run_stage1(cfg).motion, "coupled", spec.centre_of_mass)
    return path, S.motion_to_dict(m)


def _tables(folder):
    ev = pd.read_parquet(folder / "events.parquet").sort_values(["id", "event", "deck"]).reset_index(drop=True)
    fr = pd.read_parquet(folder / "particles.parquet")
    return ev, fr


@pytest.mark.parametrize("shaped", [False, True], ids=["spheres", "clumps-fibres-feed"])
def test_interrupted_and_resumed_equals_uninterrupted(tmp_path, capfd, shaped):
    """Also for damaged checkpoints (spheres): a truncated newest one falls back to the
    previous one; both damaged start afresh; either way the result is the uninterrupted run's."""
    import taichi as ti

    from pipeline import checkpoint as CK
    from pipeline import study as S

    path, motion = _setup(tmp_path, shaped)
    S.run_dem(tmp_path / "once", str(path), "coupled", 3, motion, progress=False)
    ti.reset()
    with pytest.raises(S.RunInterrupted):
        S.run_dem(tmp_path / "twice", str(path), "coupled", 3, motion, progress=False, stop_after=0.04)
    ti.reset()
    assert (tmp_path / "twice" / S.CHECKPOINT).is_file()
    assert not (tmp_path / "twice" / "particles.parquet").exists()
    if not shaped:   # damaged checkpoints, from copies of the interrupted run
        for case in ("newest_damaged", "both_damaged"):
            shutil.copytree(tmp_path / "twice", tmp_path / case)
    res = S.run_dem(tmp_path / "twice", str(path), "coupled", 3, motion, progress=False)
    ti.reset()
    assert not (tmp_path / "twice" / S.CHECKPOINT).exists()
    assert not (tmp_path / "twice" / CK.previous(S.CHECKPOINT)).exists()
    ev1, fr1 = _tables(tmp_path / "once")
    ev2, fr2 = _tables(tmp_path / "twice")
    pd.testing.assert_frame_equal(ev1, ev2, check_exact=True)
    pd.testing.assert_frame_equal(fr1, fr2, check_exact=True)   # bit for bit, every frame
    assert res["steps"] * res["time_step_s"] == pytest.approx(0.08, abs=0.01)  # whole output intervals
    import json
    meta = json.loads((tmp_path / "twice" / "run.json").read_text())
    assert meta["resumed_from_s"] == pytest.approx(0.04, abs=0.011)
    if shaped:
        return
    # the newest checkpoint truncated (a write cut short), a temporary file of a killed write
    # beside it: resumed from the previous checkpoint (t = 0.02 s), the same result
    ck = tmp_path / "newest_damaged" / S.CHECKPOINT
    ck.write_bytes(ck.read_bytes()[:1000])
    stale = tmp_path / "newest_damaged" / ".checkpoint.npz.x1y2z3.tmp"
    stale.write_bytes(b"half a checkpoint")
    capfd.readouterr()
    S.run_dem(tmp_path / "newest_damaged", str(path), "coupled", 3, motion, progress=False)
    ti.reset()
    err = capfd.readouterr().err
    assert f"{ck}: damaged checkpoint (BadZipFile" in err and "continuing from the previous checkpoint" in err
    assert f"removed the temporary file {stale}" in err and not stale.exists()
    meta = json.loads((tmp_path / "newest_damaged" / "run.json").read_text())
    assert meta["resumed_from_s"] == pytest.approx(0.02, abs=0.011)
    for a, b in zip((ev1, fr1), _tables(tmp_path / "newest_damaged")):
        pd.testing.assert_frame_equal(a, b, check_exact=True)
    # both damaged: nothing to resume, the run starts afresh and says so; the same result
    for name in (S.CHECKPOINT, CK.previous(S.CHECKPOINT).name):
        (tmp_path / "both_damaged" / name).write_bytes(b"")
    S.run_dem(tmp_path / "both_damaged", str(path), "coupled", 3, motion, progress=False)
    ti.reset()
    err = capfd.readouterr().err
    assert err.count("damaged checkpoint") == 2 and "the run starts afresh from t = 0" in err
    assert json.loads((tmp_path / "both_damaged" / "run.json").read_text())["resumed_from_s"] is None
    for a, b in zip((ev1, fr1), _tables(tmp_path / "both_damaged")):
        pd.testing.assert_frame_equal(a, b, check_exact=True)


def test_checkpoint_of_another_job_is_ignored(tmp_path):
    import taichi as ti

    from pipeline import study as S

    path, motion = _setup(tmp_path)
    with pytest.raises(S.RunInterrupted):
        S.run_dem(tmp_path / "r", str(path), "coupled", 3, motion, progress=False, stop_after=0.02)
    ti.reset()
    # another seed is another job: it starts afresh instead of continuing the foreign state
    res = S.run_dem(tmp_path / "r", str(path), "coupled", 4, motion, progress=False)
    ti.reset()
    import json
    assert json.loads((tmp_path / "r" / "run.json").read_text())["resumed_from_s"] is None
    assert res["seed"] == 4


def test_sigterm_writes_checkpoint(tmp_path):
    """A real SIGTERM during a run: the process checkpoints, leaves the STOP marker and exits.
    The run is long (2 s of simulated time, tens of seconds of work), so that the signal, sent
    a second after the first frame, finds it still stepping."""
    import json

    path, motion = _setup(tmp_path, duration=2.0)
    (tmp_path / "motion.json").write_text(json.dumps(motion))
    code = ("import json, sys; from pipeline import study as S; "
            f"S.run_dem(r'{tmp_path / 'runs' / 'r'}', r'{path}', 'coupled', 3, "
            f"json.load(open(r'{tmp_path / 'motion.json'}')), progress=True)")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=root, stderr=subprocess.PIPE, text=True)
    # wait until the run is stepping (its first progress line or the first periodic checkpoint)
    t0 = time.time()
    while time.time() - t0 < 120 and not (tmp_path / "runs" / "r" / ".frames").exists():
        time.sleep(0.2)
    time.sleep(1.0)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    if proc.returncode == 0:
        pytest.skip("the run finished before the signal arrived")
    assert "RunInterrupted" in err and "signal" in err
    assert (tmp_path / "runs" / "r" / "checkpoint.npz").is_file()
    assert (tmp_path / "runs" / "STOP").is_file()
