"""pipeline/stop_rule.py: when a run may stop (hand-made particle histories), and a tiny DEM
run that stops by the rule, interrupted and resumed, at the same time as in one go."""

import json
import math

import numpy as np
import pytest

from pipeline.config import ConfigError
from pipeline.stop_rule import StopRule, left_times, parse_until, stop_reason


def _batch():
    """Four roots (1 g each) and two CCF (0.1 g) fed at 0; the roots leave at 1, 2, 3 s and never,
    the CCF at 0.5 s and 4 s."""
    species = np.array(["ginseng"] * 4 + ["ccf"] * 2)
    mass = np.array([1e-3] * 4 + [1e-4] * 2)
    return species, mass, np.zeros(6), np.array([1.0, 2.0, 3.0, np.inf, 0.5, 4.0])


def test_product_fraction_and_empty_deck():
    species, mass, fed, left = _batch()
    rule = StopRule(product_fraction=0.5)
    frames = np.arange(0, 41) * 0.1
    assert stop_reason(1.9, rule, "ginseng", species, mass, fed, left, frames[:20]) is None   # 1 of 4 roots
    assert "50.0 % of the ginseng" in stop_reason(2.0, rule, "ginseng", species, mass, fed, left, frames[:21]).reason
    assert stop_reason(3.5, StopRule(0.9), "ginseng", species, mass, fed, left, frames[:36]) is None   # 75 %
    left[3] = 3.8
    assert stop_reason(3.9, StopRule(), "ginseng", species, mass, fed, left, frames[:40]) is None  # a CCF is still on
    assert stop_reason(4.0, StopRule(), "ginseng", species, mass, fed, left, frames).reason == "the top deck is empty"
    later = fed.copy()
    later[0] = 5.0                                             # one root not fed yet: not empty
    left[0] = np.inf
    assert stop_reason(4.0, StopRule(), "ginseng", species, mass, later, left, frames) is None


def test_steady_state_then_measuring_window():
    """Continuous feed of 1 g every 0.1 s; each particle leaves 0.35 s after it was fed: from
    t = 0.35 + window on, outflow = inflow over the window; stop measure_window later."""
    fed = np.arange(100) * 0.1
    left = fed + 0.35
    species, mass = np.array(["ginseng"] * 100), np.full(100, 1e-3)
    rule = StopRule(window=1.0, tolerance=0.01, measure_window=0.5)
    frames = np.round(np.arange(0, 101) * 0.1, 10)
    stops = [t for k, t in enumerate(frames)
             if stop_reason(t, rule, "ginseng", species, mass, fed, np.where(left <= t, left, np.inf), frames[:k + 1])]
    # (t_s - 1, t_s] holds 10 feeds, and 10 departures once the particles fed in (t_s - 1.35, t_s - 0.35]
    # were all fed after 0: t_s - 1.35 >= -0.05, the first output time t_s = 1.3
    t_first = stops[0]
    assert t_first == pytest.approx(1.8)     # steady first at 1.3: (0.3, 1.3] has 10 in, 10 out; + 0.5
    stop = stop_reason(t_first, rule, "ginseng", species, mass, fed, np.where(left <= t_first, left, np.inf), frames[:19])
    assert "steady state at t = 1.3 s" in stop.reason and stop.measure_from == pytest.approx(1.3)


def test_left_times_from_detector_rows_incrementally():
    rows = [(0, "passed_deck", 1, 0.4, 0, 0, 0),      # through the lower deck: not the top deck
            (1, "passed_deck", 0, 0.2, 0, 0, 0), (1, "discharged", 1, 0.5, 0, 0, 0),
            (2, "left_domain", -1, 0.3, 0, 0, 0)]
    out = left_times(4, rows[:2])
    left_times(4, rows[2:], out)
    assert out.tolist() == [np.inf, 0.2, 0.3, np.inf]


@pytest.mark.parametrize("data, continuous, message", [
    ({"product_fraction": 1.5}, False, "dem.until.product_fraction: must lie in"),
    ({"window": 1.0}, False, "dem.until.window: the steady-state rule needs a continuous feed"),
    ({"tolerance": 0.1}, True, "dem.until.window: missing"),
    ({"fraction": 0.9}, False, "dem.until"),
])
def test_bad_until(data, continuous, message):
    with pytest.raises(ConfigError, match=message.replace(".", r"\.")):
        parse_until(data, continuous)


def test_dem_run_stops_by_the_rule_and_resumes_to_the_same_stop(tmp_path):
    """The tiny study's coupled run, allowed 0.6 s, stops once 25 % of its ginseng has left the
    top deck; run.json says why and when. Stopped at 0.04 s and resumed it stops at the same step."""
    import taichi as ti
    import yaml

    from pipeline import study as S
    from pipeline.config import load_yaml
    from tiny_study import tiny_config

    cfg = tiny_config(duration=0.6, checkpoint_interval=0.02)
    cfg["dem"]["until"] = {"product_fraction": 0.25}
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    spec = S.parse_stage2(load_yaml(path), tmp_path)
    motion = S.motion_to_dict(S.run_motion(S.run_stage1(load_yaml(path)).motion, "coupled", spec.centre_of_mass))
    once = S.run_dem(tmp_path / "once", str(path), "coupled", 3, motion, progress=False)
    ti.reset()
    meta = json.loads((tmp_path / "once" / "run.json").read_text())
    assert "of the ginseng has left the top deck" in meta["stop_reason"]
    assert meta["duration"] < 0.6 and meta["max_duration_s"] == pytest.approx(0.6, abs=0.01)
    assert meta["roles"] == {"product": "ginseng", "fines": "ccf"}
    from pipeline import metrics as M
    acc = M.account(M.load_run(tmp_path / "once"))
    g = acc.table[acc.table["species"] == "ginseng"]
    share = g.loc[g["outcome"] != "on_deck", "mass"].sum() / g["mass"].sum()
    assert share >= 0.25                                    # the rule's condition holds at the stop ...
    prev = M.account(M.load_run(tmp_path / "once"), meta["duration"] - meta["output_interval_s"])
    g = prev.table[prev.table["species"] == "ginseng"]
    assert g.loc[g["outcome"] != "on_deck", "mass"].sum() / g["mass"].sum() < 0.25   # ... not one frame before
    with pytest.raises(S.RunInterrupted):
        S.run_dem(tmp_path / "twice", str(path), "coupled", 3, motion, progress=False, stop_after=0.04)
    ti.reset()
    twice = S.run_dem(tmp_path / "twice", str(path), "coupled", 3, motion, progress=False)
    ti.reset()
    assert twice["steps"] == once["steps"]
    assert json.loads((tmp_path / "twice" / "run.json").read_text())["stop_reason"] == meta["stop_reason"]


def test_rest_rule_needs_two_quiet_frames_and_the_whole_feed():
    """bed_motion is the largest displacement between two frames over their interval; a sphere
    that only chatters in place (its velocity large, its position unchanged) does not count; a
    particle new since the last frame does; the bed is at rest only when two successive
    intervals lie below 1 mm/s; a still deck at rest stops the run once everything is fed
    (REST), not before."""
    import pandas as pd

    from pipeline.stop_rule import REST, at_rest, bed_motion

    before = pd.DataFrame({"id": [4, 7], "x": [0.0, 0.01], "y": [0.0, 0.0], "z": [0.0, 0.002]})
    now = pd.DataFrame({"id": [7, 4], "x": [0.01, 3e-6], "y": [0.0, 4e-6], "z": [0.002, 0.0],
                        "vx": [0.0, 0.0], "wx": [67.0, 0.0]})   # 7: chattering in place
    assert bed_motion(now, before, 0.01) == pytest.approx(5e-4, rel=1e-12)   # 5 um in 10 ms
    assert bed_motion(now, before.iloc[:1], 0.01) == math.inf                  # 7 is new
    assert bed_motion(now, None, 0.01) == math.inf and bed_motion(now.iloc[:0], None, 0.01) == 0
    quiet, moving = 5e-4, 2e-3
    assert at_rest(quiet, quiet)
    assert not at_rest(quiet, moving) and not at_rest(moving, quiet)
    species, mass, fed, left = _batch()
    frames = np.arange(0, 2.01, 0.1)
    assert stop_reason(2.0, StopRule(0.9), "ginseng", species, mass, fed, left, frames, resting=True).reason == REST
    later = fed.copy()
    later[0] = 3.0   # a root still to be fed
    assert stop_reason(2.0, StopRule(0.9), "ginseng", species, mass, later, left, frames, resting=True) is None
    assert stop_reason(2.0, StopRule(0.9), "ginseng", species, mass, fed, left, frames) is None


def test_still_deck_run_stops_at_rest_and_resumes_to_the_same_stop(tmp_path):
    """The tiny study's charge on a still deck closed at both ends (the spheres would roll off
    it), allowed 2 s, stops once it is at rest, with its last frame at rest. Interrupted and
    resumed, it stops at the same step."""
    import taichi as ti
    import yaml

    from pipeline import metrics as M
    from pipeline import study as S
    from pipeline.motion import DeckMotion
    from pipeline.stop_rule import REST, REST_SPEED, bed_motion
    from tiny_study import tiny_config

    cfg = tiny_config(duration=2.0, checkpoint_interval=0.1)
    cfg["deck"]["end_walls"] = "both"
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    still = S.motion_to_dict(DeckMotion.still())
    once = S.run_dem(tmp_path / "once", str(path), "x", 3, still, progress=False)
    ti.reset()
    meta = json.loads((tmp_path / "once" / "run.json").read_text())
    assert meta["stop_reason"] == REST and meta["duration"] < 2.0
    last = M.load_run(tmp_path / "once").frames(t_min=meta["duration"] - 1e-9)
    frames = M.load_run(tmp_path / "once").frames()
    times = np.unique(frames["time"])
    before = frames[np.isclose(frames["time"], times[-2])]
    assert len(last) and bed_motion(last, before, times[-1] - times[-2]) < REST_SPEED
    with pytest.raises(S.RunInterrupted):
        S.run_dem(tmp_path / "twice", str(path), "x", 3, still, progress=False,
                  stop_after=0.5 * meta["duration"])
    ti.reset()
    twice = S.run_dem(tmp_path / "twice", str(path), "x", 3, still, progress=False)
    ti.reset()
    assert twice["steps"] == once["steps"]
