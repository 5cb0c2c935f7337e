"""The accounting's quiet test (kernels/region.py) against the host's full check
(pipeline.accounting.Detector), point by point, and a study run with and without it."""

import math

import numpy as np
import pandas as pd

from pipeline.accounting import Detector, Geometry, PlateBox, rotation

A = math.radians(15.0)


def _geometry(periodic=False):
    """A 0.2 x 0.1 m plate 3 mm thick inclined 15 deg, discharge 2 cm past its lower edge, in a
    1 x 1 x 1.5 m box (no x limits on a periodic width)."""
    from kernels.deck import inclined_rot

    rot = np.asarray(inclined_rot(A))
    top = PlateBox(np.zeros(3), rot, 0.1, math.inf if periodic else 0.05, 0.003)
    lo, hi = np.array([-0.5, -0.5, -0.5]), np.array([0.5, 0.5, 1.0])
    if periodic:
        lo[0], hi[0] = -math.inf, math.inf
    return Geometry([top], [0.1 * math.cos(A) + 0.02], (np.zeros(3), rot[:, 2]), lo, hi)


def _pose():
    """A deck turned 0.02 rad about x and moved (centre 5 cm below the plate)."""
    return np.array([0.0, 0.0, -0.05]), rotation([0.02, 0.0, 0.0]), np.array([0.0, 0.003, -0.002])


def _flags(ti, points, pose, region, body=None, chain=None, X=np.zeros((0, 3)), frozen=(0, 0)):
    """Per point (and per clump centre after them): does the quiet test count it? The count for
    the first k + 1 spheres less that for the first k."""
    from kernels.region import QuietTest
    from kernels.state import State

    n = len(points)
    st = State(max(n, 1))
    st.upload(pos=points, radius=np.full(n, 1e-3),
              body=np.full(n, -1) if body is None else body,
              chain=np.full(n, -1) if chain is None else chain)
    cx = ti.Vector.field(3, ti.f64, shape=max(len(X), 1))
    if len(X):
        cx.from_numpy(np.asarray(X, float))
    count = ti.field(ti.i32, shape=())
    count[None] = frozen[0]
    q = QuietTest(st, cx, count)
    q.set_region(*region)
    c, R, u = pose
    flat = np.concatenate([c, R.ravel(), u])
    counts = [q.count(k, 0, flat, frozen[1]) for k in range(n + 1)]
    counts += [q.count(n, b, flat, frozen[1]) for b in range(1, len(X) + 1)]
    return np.diff(counts), counts[0]


def _host_events(points, pose, geom):
    """(n,) bool: the host's full check finds an event for each point, a free sphere alone."""
    out = []
    for p in points:
        det = Detector(geom, 1)
        det.check(0.0, np.array([0]), p[None, :], np.array([1]), pose)
        out.append(len(det.rows) > 0)
    return np.array(out)


def test_quiet_test_flags_exactly_the_host_events(taichi):
    """Random points around the plate (above it, in it, under it, under its plane extended past
    the upper edge where nothing was crossed, past the discharge end, outside the box): the
    kernel flags exactly the points where the host's check finds an event, non-periodic and
    periodic, on a moved and turned deck."""
    rng = np.random.default_rng(3)
    pose = _pose()
    for periodic in (False, True):
        geom = _geometry(periodic)
        region = Detector(geom, 1).quiet_region()
        pts = rng.uniform([-0.1, -0.2, -0.08], [0.1, 0.2, 0.08], size=(600, 3))
        pts = np.vstack([pts, [[0, 0, 0.6], [0, 0, 1.2], [0.7, 0, 0]]])   # inside; above the box; beside
        host = _host_events(pts, pose, geom)
        kern, _ = _flags(taichi, pts, pose, region)
        assert 100 < host.sum() < 500          # every kind of point is there
        assert (kern.astype(bool) == host).all()
        assert bool(kern[-1]) != periodic      # x beyond the box counts only with side limits


def test_points_on_a_face_are_flagged_when_the_host_finds_an_event(taichi):
    """Points 1e-12 m either side of each face: rounding cannot hide an event (the test's faces
    are widened by its tolerance, so it flags both sides)."""
    geom = _geometry()
    still = (np.zeros(3), np.eye(3), np.zeros(3))
    top = geom.decks[0]
    n = top.rot[:, 2]
    end = geom.discharge_y[0]
    pts = []
    for e in (-1e-12, 1e-12):
        pts.append(top.origin + (-top.thick + e) * n)          # the plate's bottom face
        pts.append([0.0, end + e, 0.2])                         # the discharge end
        pts.append([0.0, 0.0, geom.hi[2] + e])                  # the box's top
    pts = np.array(pts, float)
    host = _host_events(pts, still, geom)
    kern, _ = _flags(taichi, pts, still, Detector(geom, 1).quiet_region())
    assert host.tolist() == [True, False, False, False, True, True]
    assert kern.tolist() == [1] * 6


def test_clumps_by_their_centre_fibres_by_the_plane_and_frozen_spheres(taichi):
    """A clump member is not tested but its centre is; a fibre sphere under the plate's plane
    extended past its upper edge counts (a fibre's centre is the mean of its spheres, and only
    the plane is convex), a free sphere there does not; a changed frozen count counts once."""
    geom = _geometry()
    still = (np.zeros(3), np.eye(3), np.zeros(3))
    region = Detector(geom, 1).quiet_region()
    y_out = -0.1 * math.cos(A) - 0.01                          # up-slope of the upper edge
    past_edge = [0.0, y_out, -y_out * math.tan(A) - 0.03]      # under the plane, outside the plate
    under = [0.0, 0.0, -0.02]                                  # under the plate
    pts = np.array([past_edge, past_edge, under], float)
    kern, _ = _flags(taichi, pts, still, region, body=np.array([-1, -1, 0]),
                     chain=np.array([-1, 0, -1]), X=np.array([under, [0.0, 0.0, 0.05]]))
    assert kern.tolist() == [0, 1, 0, 1, 0]   # free, fibre, clump member; clump centres under, above
    _, none = _flags(taichi, np.zeros((0, 3)), still, region, frozen=(2, 1))
    assert none == 1


def test_a_run_with_the_quiet_test_equals_one_with_full_checks(tmp_path, monkeypatch):
    """The tiny study with root clumps, bonded fibres and CCF fed in batches on one deck, the
    coupled run: every output and event the same bits whether each check first asks the quiet
    test or always reads every particle, and most checks quiet."""
    import yaml

    from kernels import init_taichi
    import taichi as ti

    import pipeline.dem as dem
    from pipeline.config import load_yaml
    from pipeline.study import motion_to_dict, parse_stage2, run_dem, run_motion, run_stage1
    from tests.tiny_study import shaped_config

    cfg = shaped_config(duration=0.2)
    del cfg["deck"]["stack"]   # what passes the deck leaves at once (a second deck: full checks)
    study = tmp_path / "shaped.yaml"
    study.write_text(yaml.safe_dump(cfg, sort_keys=False))
    config = load_yaml(study)
    spec = parse_stage2(config, study.parent)
    motion = motion_to_dict(run_motion(run_stage1(config).motion, "coupled", spec.centre_of_mass))
    quiet = dem.Simulation.nothing_to_report
    answers = []

    def counted(self, pose, region):
        answers.append(quiet(self, pose, region))
        return answers[-1]

    runs = {}
    for name, test in (("full", lambda self, pose, region: False), ("quiet", counted)):
        monkeypatch.setattr(dem.Simulation, "nothing_to_report", test)
        init_taichi(threads=1)
        try:
            run_dem(tmp_path / name, str(study), "coupled", 1, motion, progress=False)
        finally:
            ti.reset()
        runs[name] = {f: pd.read_parquet(tmp_path / name / f"{f}.parquet")
                      for f in ("particles", "events")}
    assert len(runs["full"]["events"]) > 0
    for f in ("particles", "events"):
        pd.testing.assert_frame_equal(runs["full"][f], runs["quiet"][f], check_exact=True)
    assert np.mean(answers) > 0.5
