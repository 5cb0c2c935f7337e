"""Per-particle event detection on the host for a screening DEM run (stage 2 -> stage 3).

Every ``check_interval`` the host reads the particle states and classifies each particle that
is still in the simulation, in the deck's *rest* frame (the deck pose is undone, so a moving
deck is judged against its own plates):

``passed_deck`` (deck k)
    its centre lies below the bottom face of plate k (the perforated inclined section of the
    top deck, k = 0; the stacked deck below, k = 1, ...) inside the plate's outline seen from
    above (its vertical projection onto the plate lies within |xi| < W/2, |s| < L/2 of the
    plate's own axes; see `PlateBox.below`). A solid plate cannot be crossed by a sphere centre,
    so this happens only through an aperture.
``discharged`` (deck k)
    its centre lies beyond the discharge end of deck k: for the top deck, past the end of the
    horizontal discharge section (or of the inclined plate), above the top deck's plane
    extended; for a lower deck, past that deck's end after passing the deck above.
``left_domain``
    anything else that takes it out: the engine froze it below the domain floor, or its centre
    is outside the domain box.

At most one event per (id, event, deck); the first of passed_deck(0) / discharged(0) /
left_domain decides the particle's outcome (pipeline/metrics.py). A particle that was
discharged (from any deck) or left the domain is removed at once (`pipeline.dem.Simulation.remove`:
its spheres get ``alive = 0``, a clump leaves the body arrays, a fibre's bonds are cut), so it
costs nothing (no contacts, no integration) and appears in no later frame. A particle that passed the top deck stays (riding on the deck
below) until it leaves over that deck's end. A particle that passed the LOWEST deck is removed
at once as well: nothing below it can touch it again, and its outcome is decided, so its fall to
the domain floor (the fastest motion in the run, which would set the pace of the neighbour-list
builds) is not simulated: it gets its left_domain event at the same check.

On a periodic deck width (``deck.periodic_width``) nothing leaves across x: the plates have no
side edges (``half_wid`` = inf in `PlateBox.below`) and the domain box has no x limits, so a
particle is judged by its height and its position along the deck alone (the output positions
are wrapped into [-W/2, W/2), `pipeline.dem`).

Event times are the check time (resolution = ``check_interval``), positions the centre at that
time (lab frame). Exactness of the bookkeeping is per particle and tested (tests/test_accounting.py):
fed = on deck + passed + discharged + left, in count and mass, to the last particle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from pipeline.metrics import EVENT_COLUMNS



@dataclass(frozen=True)
class PlateBox:
    """One plate as the accounting sees it: origin (3,), rotation (3, 3) (columns = plate axes in
    the deck frame), half length/width and thickness [m]."""

    origin: np.ndarray
    rot: np.ndarray
    half_len: float
    half_wid: float
    thick: float

    def local(self, p_d: np.ndarray) -> np.ndarray:
        """Plate coordinates (n, 3) of deck-frame points (n, 3)."""
        return (p_d - self.origin) @ self.rot

    def below(self, p_d: np.ndarray) -> np.ndarray:
        """(n,) bool: the point lies below the plate's bottom face and inside the plate's outline
        seen from above (its vertical projection onto the plate lies within the plate). The
        vertical projection matters for an inclined plate: a sphere that falls past the plate's
        upper edge is below the plate's plane extended, and inside its footprint in slope
        coordinates, yet it never crossed the plate."""
        n = self.rot[:, 2]
        d = (p_d - self.origin) @ n                  # signed distance from the upper face
        proj = p_d.copy()
        proj[:, 2] -= d / n[2]                       # straight up (or down) onto the upper face
        loc = self.local(proj)
        return (d < -self.thick) & (np.abs(loc[:, 0]) < self.half_wid) & (np.abs(loc[:, 1]) < self.half_len)


@dataclass
class Geometry:
    """What the detector needs of the deck: the plates whose passage is an event (``decks``,
    index = deck number), the discharge limits and the domain box (deck frame) [m]."""

    decks: list                       # PlateBox per deck level (0 = top, perforated section)
    discharge_y: list                 # per deck: deck-frame y beyond which a particle has left
    top_plane: tuple                  # (point (3,), normal (3,)) of the top deck's inclined plane
    lo: np.ndarray                    # domain box [m]
    hi: np.ndarray


def geometry_from_plates(plates, deck, lo, hi) -> Geometry:
    """Build the detector geometry from `pipeline.dem.deck_plates` output and the parsed deck
    (a periodic width: plates without side edges, no x limits of the domain)."""
    a = deck.inclination_rad
    periodic = bool(getattr(deck, "periodic_width", False))

    def half_wid(p):
        return math.inf if periodic else 0.5 * p["width"]

    main = plates[0]
    boxes = [PlateBox(np.asarray(main["origin"], float), np.asarray(main["rot"], float),
                      0.5 * main["length"], half_wid(main), main["thickness"])]
    end0 = 0.5 * deck.length * math.cos(a) + deck.discharge_length
    discharge_y = [end0]
    k0 = 1 + (deck.feed_length > 0) + (deck.discharge_length > 0)
    for p in plates[k0:]:
        boxes.append(PlateBox(np.asarray(p["origin"], float), np.asarray(p["rot"], float),
                              0.5 * p["length"], half_wid(p), p["thickness"]))
        discharge_y.append(float(p["origin"][1]) + 0.5 * p["length"] * math.cos(a))
    normal = np.asarray(main["rot"], float)[:, 2]
    lo, hi = np.array(lo, float), np.array(hi, float)
    if periodic:
        lo[0], hi[0] = -math.inf, math.inf
    return Geometry(boxes, discharge_y, (np.zeros(3), normal), lo, hi)


@dataclass
class Detector:
    """Event bookkeeping of one run (host side, numpy). State is plain arrays so it can be saved
    in a checkpoint (`state` / `restore`)."""

    geom: Geometry
    n: int                                            # particles ever created (ids 0..n-1)
    level: np.ndarray = None                          # (n,) deck level the particle is above
    gone: np.ndarray = None                           # (n,) bool: removed (discharged / left)
    rows: list = field(default_factory=list)          # event rows (tuples of EVENT_COLUMNS)
    _region: tuple = field(default=None, repr=False)  # `quiet_region`, once computed

    def __post_init__(self):
        if self.level is None:
            self.level = np.zeros(self.n, np.int64)
        if self.gone is None:
            self.gone = np.zeros(self.n, bool)

    # ------------------------------------------------------------------ detection
    def check(self, t, ids, pos_lab, alive, pose):
        """Classify the particles of one check.

        Parameters
        ----------
        t : float, the time [s]
        ids : (m,) int, pos_lab : (m, 3) [m], alive : (m,) int (engine flag) of the particles
            in the engine's arrays (any order)
        pose : (centre (3,), R (3, 3), u (3,)) of the deck now: x = c + R (X - c) + u

        Returns
        -------
        ids to remove from the simulation (int array).
        """
        c, R, u = pose
        p_d = c + (pos_lab - c - u) @ R            # rows: R^T (x - c - u)
        remove = []
        live = ~self.gone[ids]
        for k, box in enumerate(self.geom.decks):
            sel = live & (self.level[ids] == k)
            if not sel.any():
                continue
            below = box.below(p_d[sel])
            for j in np.flatnonzero(sel)[below]:
                self._event(ids[j], "passed_deck", k, t, pos_lab[j])
                self.level[ids[j]] = k + 1
        level = self.level[ids]
        # passed the lowest deck: nothing below it (a run without decks has no "below")
        through = live & (level == len(self.geom.decks)) & (len(self.geom.decks) > 0)
        left = live & ~through & ((np.asarray(alive) == 0) | np.any(p_d < self.geom.lo, axis=1)
                                  | np.any(p_d > self.geom.hi, axis=1))
        end_y = np.asarray(self.geom.discharge_y, float)
        discharged = live & ~left & ~through & (p_d[:, 1] > end_y[np.minimum(level, len(end_y) - 1)])
        for j in np.flatnonzero(left | discharged | through):
            pid = int(ids[j])
            if discharged[j]:
                self._event(pid, "discharged", int(level[j]), t, pos_lab[j])
            else:
                self._event(pid, "left_domain", -1, t, pos_lab[j])
            self.gone[pid] = True
            remove.append(pid)
        return np.array(remove, np.int64)

    def quiet_region(self):
        """What the engine's quiet test needs (`kernels.region.QuietTest`,
        `pipeline.dem.Simulation.nothing_to_report`) for particles at deck level 0: (lo, hi,
        origin, rot, half_len, half_wid, thick, end_y), the domain box, the top plate
        (`PlateBox`) and the top deck's discharge end, in the deck frame [m]; the same tuple at
        every call. None while a live particle has passed the top deck: its events (on a deck
        below, or through the lowest) are not covered."""
        if np.any(self.level[~self.gone] > 0):
            return None
        if self._region is None:
            if self.geom.decks:
                top = self.geom.decks[0]
                plate = (top.origin, top.rot, top.half_len, top.half_wid, top.thick)
            else:   # nothing to pass through
                plate = (np.zeros(3), np.eye(3), 0.0, 0.0, math.inf)
            self._region = (self.geom.lo, self.geom.hi, *plate, float(self.geom.discharge_y[0]))
        return self._region

    def _event(self, pid, event, deck, t, x):
        self.rows.append((int(pid), event, int(deck), float(t), float(x[0]), float(x[1]), float(x[2])))

    def events(self) -> pd.DataFrame:
        """The events so far in the binding ``events.parquet`` columns."""
        return pd.DataFrame(self.rows, columns=list(EVENT_COLUMNS)).astype(
            {"id": "int64", "event": str, "deck": "int64", "time": "float64", "x": "float64", "y": "float64",
             "z": "float64"})

    # ----------------------------------------------------------------- checkpoint
    def state(self) -> dict:
        """Arrays that restore this detector exactly (for `numpy.savez`)."""
        ev = self.events()
        return {"acc_level": self.level, "acc_gone": self.gone,
                "acc_ev_id": ev["id"].to_numpy(), "acc_ev_event": ev["event"].to_numpy(dtype=str),
                "acc_ev_deck": ev["deck"].to_numpy(),
                "acc_ev_txyz": ev[["time", "x", "y", "z"]].to_numpy(float).reshape(-1, 4)}

    def restore(self, data) -> None:
        self.level = np.array(data["acc_level"], np.int64)
        self.gone = np.array(data["acc_gone"], bool)
        self.rows = [(int(i), str(e), int(d), *map(float, txyz)) for i, e, d, txyz in
                     zip(data["acc_ev_id"], data["acc_ev_event"], data["acc_ev_deck"], data["acc_ev_txyz"])]


def deck_pose(motion, t):
    """(centre (3,), R (3, 3), u (3,)) of the deck at time t [s]; a still deck if motion is None."""
    if motion is None:
        return np.zeros(3), np.eye(3), np.zeros(3)
    q = motion.displacement(t)
    return np.asarray(motion.centre, float), rotation(q[3:]), q[:3]


def rotation(theta) -> np.ndarray:
    """Rotation matrix of the rotation vector theta [rad] (Rodrigues), as `Engine.set_deck_pose`."""
    th = np.asarray(theta, float)
    a = float(np.linalg.norm(th))
    if a < 1e-300:
        return np.eye(3)
    k = th / a
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K
