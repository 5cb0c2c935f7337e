"""The job executor: spawn pool and a real Dask LocalCluster give the same results, finished
jobs are never recomputed (calls counted by marker files), failures are named; sweeps."""

import hashlib
import json
import os
import uuid
from pathlib import Path

import pytest

from pipeline.config import ConfigError
from pipeline.executor import (FAILED, MARKER, Job, JobError, expand_sweep, failed_runs, finished, run_jobs,
                               set_dotted, variant_jobs)


# job functions must be importable by the worker processes: module level
def square_job(folder, value, calls):
    """Counts its calls by leaving one file per call in ``calls``; writes one output file."""
    Path(calls, f"{uuid.uuid4().hex}.call").write_text(str(value))
    Path(folder, "out.json").write_text(json.dumps({"value": value}))
    return {"square": value * value, "pid": os.getpid()}


def failing_job(folder, calls):
    Path(calls, f"{uuid.uuid4().hex}.call").write_text("x")
    raise ValueError("boom at the feed end")


def config_job(folder, config, calls):
    Path(calls, f"{uuid.uuid4().hex}.call").write_text("c")
    return {"f": config["exciters"][0]["frequency_hz"], "incl": config["deck"]["inclination_deg"]}


def flaky_job(folder, flag):
    """Fails while the file ``flag`` exists."""
    if Path(flag).exists():
        raise ValueError("flag set")
    return {"ok": True}


def lost_worker_job(folder):
    os._exit(3)   # the worker process dies without a Python error


def path_job(folder, where):
    return {"where": str(where)}


def bad_result_job(folder):
    return {"value": object()}


def _calls(d):
    return len(list(Path(d).glob("*.call")))


def _jobs(root, calls, values=(1, 2, 3)):
    return [Job(f"v{v}", square_job, Path(root) / f"v{v}", {"value": v, "calls": str(calls)}) for v in values]


def test_local_spawn_pool_runs_each_job_once(tmp_path):
    calls = tmp_path / "calls"
    calls.mkdir()
    res = run_jobs(_jobs(tmp_path / "out", calls), workers=2)
    assert [r.status for r in res] == ["done"] * 3
    assert [r.result["square"] for r in res] == [1, 4, 9]
    assert all(r.result["pid"] != os.getpid() for r in res)          # ran in worker processes
    assert _calls(calls) == 3
    marker = json.loads((tmp_path / "out" / "v2" / MARKER).read_text())
    assert marker["job"] == "v2" and marker["result"]["square"] == 4 and len(marker["key"]) == 64
    assert marker["versions"]["python"] and marker["wall_s"] >= 0
    again = run_jobs(_jobs(tmp_path / "out", calls), workers=2)
    assert [r.status for r in again] == ["skipped"] * 3
    assert [r.result["square"] for r in again] == [1, 4, 9]
    assert _calls(calls) == 3                                         # nothing recomputed


def test_dask_local_cluster_same_results_and_skips(tmp_path):
    pytest.importorskip("dask")
    distributed = pytest.importorskip("distributed")   # the screenlab[dask] extra (in [test] too)
    LocalCluster = distributed.LocalCluster

    calls = tmp_path / "calls"
    calls.mkdir()
    local = run_jobs(_jobs(tmp_path / "local", calls), workers=0)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, host="127.0.0.1",
                      protocol="tcp", dashboard_address=None) as cluster:
        address = cluster.scheduler_address
        assert address.startswith("tcp://127.0.0.1:")
        res = run_jobs(_jobs(tmp_path / "dask", calls), scheduler=address)
        assert [r.status for r in res] == ["done"] * 3
        assert [r.result["square"] for r in res] == [r.result["square"] for r in local]
        for v in (1, 2, 3):
            assert (tmp_path / "dask" / f"v{v}" / "out.json").read_text() == (tmp_path / "local" / f"v{v}" / "out.json").read_text()
        assert _calls(calls) == 6
        # add one job: only it runs
        res = run_jobs(_jobs(tmp_path / "dask", calls, values=(1, 2, 3, 4)), scheduler=address)
        assert [r.status for r in res] == ["skipped"] * 3 + ["done"]
        assert _calls(calls) == 7
        # a failure on the cluster is named too
        with pytest.raises(JobError, match="job 'bad' failed: ValueError: boom at the feed end"):
            run_jobs([Job("bad", failing_job, tmp_path / "dask" / "bad", {"calls": str(calls)})], scheduler=address)


def test_failure_is_named_and_others_finish(tmp_path):
    calls = tmp_path / "calls"
    calls.mkdir()
    jobs = _jobs(tmp_path / "out", calls, values=(5,)) + [Job("rz", failing_job, tmp_path / "out" / "rz", {"calls": str(calls)})]
    with pytest.raises(JobError) as info:
        run_jobs(jobs, workers=2)
    assert str(info.value) == "job 'rz' failed: ValueError: boom at the feed end"
    assert (tmp_path / "out" / "v5" / MARKER).is_file() and not (tmp_path / "out" / "rz" / MARKER).exists()
    res = run_jobs(jobs, workers=0, raise_on_failure=False)
    assert [r.status for r in res] == ["skipped", "failed"]
    assert "boom" in res[1].traceback
    assert _calls(calls) == 3                 # v5 once, rz twice (a failed job is retried)


def test_failed_job_keeps_its_traceback_until_it_succeeds(tmp_path):
    flag = tmp_path / "flag"
    flag.write_text("x")
    job = Job("rx", flaky_job, tmp_path / "runs" / "rx", {"flag": str(flag)})
    ok = Job("z", path_job, tmp_path / "runs" / "z", {"where": "here"})
    res = run_jobs([job, ok], workers=2, raise_on_failure=False)
    assert [r.status for r in res] == ["failed", "done"]
    text = (tmp_path / "runs" / "rx" / FAILED).read_text()
    lines = text.splitlines()
    assert lines[0] == "ValueError: flag set" and lines[1].startswith("job 'rx' (") and "failed after" in lines[1]
    assert "Traceback (most recent call last)" in text and "in flaky_job" in text
    assert failed_runs(tmp_path / "runs") == {"rx": "ValueError: flag set"}
    flag.unlink()
    assert run_jobs([job, ok], workers=0)[0].status == "done"
    assert failed_runs(tmp_path / "runs") == {} and not (tmp_path / "runs" / "rx" / FAILED).exists()


def test_lost_worker_is_named_and_others_finish(tmp_path):
    jobs = [Job("lost", lost_worker_job, tmp_path / "lost"), Job("p", path_job, tmp_path / "p", {"where": "x"})]
    res = run_jobs(jobs, workers=1, raise_on_failure=False)   # one at a time: the pool survives the loss
    assert [r.status for r in res] == ["failed", "done"]
    assert res[0].error.startswith("worker lost: BrokenProcessPool")
    assert res[0].wall_s > 0.0   # the time until the loss, not a placeholder
    assert "worker process was lost" in (tmp_path / "lost" / FAILED).read_text()


def test_scheduler_without_dask_is_one_line(tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "distributed", None)   # import distributed -> ImportError
    with pytest.raises(ConfigError) as info:
        run_jobs([Job("p", path_job, tmp_path / "p", {"where": "x"})], scheduler="tcp://127.0.0.1:1")
    assert str(info.value) == "--scheduler: needs dask and distributed, which are not installed: pip install 'screenlab[dask]'"
    assert not (tmp_path / "p").exists()


def test_changed_inputs_or_missing_marker_rerun(tmp_path):
    calls = tmp_path / "calls"
    calls.mkdir()
    run_jobs(_jobs(tmp_path / "out", calls, values=(2,)), workers=0)
    job = Job("v2", square_job, tmp_path / "out" / "v2", {"value": 7, "calls": str(calls)})   # same name, new input
    assert finished(job) is None
    assert run_jobs([job], workers=0)[0].result["square"] == 49
    (tmp_path / "out" / "v2" / MARKER).unlink()                     # an interrupted job leaves no marker
    assert run_jobs([job], workers=0)[0].status == "done"
    assert _calls(calls) == 3


def test_edited_input_file_reruns_a_finished_job(tmp_path):
    """A job's input files are part of its key: the same arguments with an edited input file
    (a study, its materials) run again; unedited, or edited back, they do not."""
    calls = tmp_path / "calls"
    calls.mkdir()
    study = tmp_path / "study.yaml"
    study.write_text("mu: 0.5\n")
    job = Job("v2", square_job, tmp_path / "out" / "v2", {"value": 2, "calls": str(calls)}, inputs=(str(study),))
    assert run_jobs([job], workers=0)[0].status == "done"
    assert run_jobs([job], workers=0)[0].status == "skipped"
    recorded = json.loads((job.folder / MARKER).read_text())["inputs"]
    assert recorded == {str(study): hashlib.sha256(b"mu: 0.5\n").hexdigest()}
    study.write_text("mu: 0.6\n")
    assert finished(job) is None
    assert run_jobs([job], workers=0)[0].status == "done"
    study.unlink()                                                   # a missing input is a change too
    assert finished(job) is None
    assert _calls(calls) == 2


def test_path_arguments_and_bad_results(tmp_path):
    res = run_jobs([Job("p", path_job, tmp_path / "p", {"where": str(tmp_path)})], workers=0)
    assert res[0].status == "done" and json.loads((tmp_path / "p" / MARKER).read_text())["kwargs"]["where"] == str(tmp_path)
    with pytest.raises(JobError, match="job 'b' failed: TypeError: the job returned dict, not a JSON-serialisable dict"):
        run_jobs([Job("b", bad_result_job, tmp_path / "b")], workers=0)
    assert not (tmp_path / "b" / MARKER).exists()


def test_bad_jobs():
    with pytest.raises(ConfigError, match="duplicate job names: a"):
        run_jobs([Job("a", square_job, "x1", {}), Job("a", square_job, "x2", {})])
    with pytest.raises(ConfigError, match="not a module-level function"):
        Job("a", lambda folder: None, "x")
    with pytest.raises(ConfigError, match="job.name"):
        Job("a/b", square_job, "x")


# ----------------------------------------------------------------------------- sweeps
BASE = {"exciters": [{"kind": "harmonic", "frequency_hz": 60.5, "force": [0, 0, 1]}],
        "deck": {"inclination_deg": 15.0, "length": 1.5}}


def test_sweep_product_of_list_and_ranges():
    cfg = BASE | {"sweep": {"parameters": {"exciters[0].frequency_hz": [55.0, 60.5],
                                           "deck.inclination_deg": {"start": 10, "stop": 20, "step": 5}}}}
    v = expand_sweep(cfg)
    assert len(v) == 6
    assert [x.values for x in v[:3]] == [{"exciters[0].frequency_hz": 55.0, "deck.inclination_deg": d} for d in (10, 15, 20)]
    assert v[0].name == "frequency_hz-55__inclination_deg-10"
    assert v[5].config["exciters"][0]["frequency_hz"] == 60.5 and v[5].config["deck"]["inclination_deg"] == 20
    assert "sweep" not in v[0].config and BASE["deck"]["inclination_deg"] == 15.0     # base untouched
    lin = expand_sweep(BASE | {"sweep": {"parameters": {"deck.length": {"start": 1.0, "stop": 2.0, "num": 5}}}})
    assert [x.config["deck"]["length"] for x in lin] == [1.0, 1.25, 1.5, 1.75, 2.0]
    fl = expand_sweep(BASE | {"sweep": {"parameters": {"deck.length": {"start": 0.1, "stop": 0.3, "step": 0.1}}}})
    assert [x.config["deck"]["length"] for x in fl] == [0.1, 0.2, 0.3]               # stop included despite rounding


def test_sweep_zip_and_dotted_list_index():
    cfg = BASE | {"sweep": {"mode": "zip", "parameters": {"exciters.0.frequency_hz": [50, 60, 70],
                                                          "deck.inclination_deg": [10, 15, 20]}}}
    v = expand_sweep(cfg)
    assert [(x.config["exciters"][0]["frequency_hz"], x.config["deck"]["inclination_deg"]) for x in v] == [(50, 10), (60, 15), (70, 20)]
    assert expand_sweep(BASE)[0].name == "base"


@pytest.mark.parametrize("sweep,match", [
    ({"parameters": {"deck.inclinaton_deg": [1, 2]}}, r"sweep.parameters.deck.inclinaton_deg: no key 'inclinaton_deg' in deck"),
    ({"parameters": {"exciters[3].frequency_hz": [1]}}, r"exciters has no item \[3\]"),
    ({"mode": "zip", "parameters": {"deck.length": [1, 2], "deck.inclination_deg": [1, 2, 3]}}, "zip needs lists of equal length"),
    ({"mode": "grid", "parameters": {"deck.length": [1]}}, "sweep.mode: must be product or zip"),
    ({"parameters": {"deck.length": {"start": 1, "stop": 2}}}, "exactly one of step, num"),
    ({"parameters": {"deck.length": {"start": 1, "stop": 2, "step": -1}}}, "does not lead from"),
    ({"parameters": {"deck.length": []}}, "an empty list"),
    ({"parameters": {}}, "must map at least one dotted key"),
    ({"parameters": {"deck.length": [1, 1]}}, "both named"),
])
def test_sweep_errors(sweep, match):
    with pytest.raises(ConfigError, match=match):
        expand_sweep(BASE | {"sweep": sweep})


def test_sweep_variants_as_jobs(tmp_path):
    calls = tmp_path / "calls"
    calls.mkdir()
    cfg = BASE | {"sweep": {"parameters": {"exciters[0].frequency_hz": [50.0, 60.0], "deck.inclination_deg": [10, 20]}}}
    jobs = variant_jobs(expand_sweep(cfg), config_job, tmp_path / "sweep", calls=str(calls))
    res = run_jobs(jobs, workers=2)
    assert [(r.result["f"], r.result["incl"]) for r in res] == [(50.0, 10), (50.0, 20), (60.0, 10), (60.0, 20)]
    assert run_jobs(jobs, workers=2)[0].status == "skipped" and _calls(calls) == 4


def test_set_dotted_in_place():
    cfg = {"a": {"b": [{"c": 1}]}}
    set_dotted(cfg, "a.b[0].c", 5)
    assert cfg == {"a": {"b": [{"c": 5}]}}
