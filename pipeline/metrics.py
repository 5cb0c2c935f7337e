"""Stage 3 metrics: pure functions on the recorded particle data of one DEM run.

Run folder format (binding; the DEM writes it, :func:`load_run` validates it)
=============================================================================
All quantities SI, all positions and velocities in the project (lab) frame (docs/conventions.md):
x across the deck, y down the deck (feed -> discharge), z up, gravity -z.

``particles.parquet`` — one row per particle (sphere or clump) per output time
    ========  =======  ====================================================================
    column    dtype    meaning
    ========  =======  ====================================================================
    time      float    output time [s]; every row of one frame has exactly the same value
    id        int      particle id (as in particle_info.parquet)
    x, y, z   float    position [m]; a clump's row is its centre of mass
    vx,vy,vz  float    velocity [m/s] (absolute, in the lab frame, not relative to the deck)
    wx,wy,wz  float    angular velocity [rad/s]
    ========  =======  ====================================================================
    A frame lists every particle that is in the simulation at that time.  A particle is
    removed from the simulation at its ``discharged`` or ``left_domain`` event and appears in
    no later frame.  After ``passed_deck`` it may stay (riding on the lower deck) or be removed.
    A frame with no particle left has no rows: a run whose run.json says it stopped with its
    top deck empty (``stop_reason``) ends at its ``duration``, the time of that last frame.

``particle_info.parquet`` — one row per particle ever created (ids unique)
    ``id`` int, ``species`` str (``"ginseng"``, ``"ccf"``, ...), ``mass`` [kg] > 0,
    ``size`` [m] > 0 (equivalent-sphere diameter), ``feed_time`` [s] >= 0 (when it was created).

``events.parquet`` — one row per event, at most one row per (id, event, deck)
    ``id`` int, ``event`` str, one of ``passed_deck`` (its centre crossed below deck ``deck``
    through an aperture), ``discharged`` (left over the discharge end of deck ``deck``),
    ``left_domain`` (anywhere else: over a side plate, back over the feed end, ...; and
    through the lowest deck, at the check of its ``passed_deck``: nothing below it is simulated);
    ``deck`` int (0 = top deck, 1 = the one below, ...; -1 for ``left_domain``);
    ``time`` [s] (>= the particle's feed_time); ``x, y, z`` [m] where it happened.

``run.json`` — ``{"dof": "x"|"y"|"z"|"rx"|"ry"|"rz"|"coupled", "duration": s,
    "deck": {"length": m, "width": m, "inclination_deg": deg, "centre": [x, y, z] (optional,
    default [0, 0, 0]: the centre of the top deck's surface at rest), "bed_height": m
    (optional, default 0.1: height above the deck plane below which a particle counts as
    part of the bed), "profile": [[y, z], ...] (optional: the vertices of a bent deck's
    surface at rest, feed end first, arc length = length; then only centre[0] is used),
    "periodic_width": bool (optional, default false: the deck is a strip periodic across x,
    positions wrapped into [-W/2, W/2); lateral measures are then not applicable, NaN)},
    ...}``; further keys (seed, time step, ...) are kept and ignored.

Deck frame
==========
The top deck is the plane through ``centre`` inclined by alpha = ``inclination_deg`` about x,
descending towards +y.  Unit vectors ([TLIVS] Figs. 8-13 decompose velocity this way):
``e_x = (1, 0, 0)`` across, ``e_s = (0, cos a, -sin a)`` down the slope, ``e_n = (0, sin a, cos a)``
normal, up.  Deck coordinates of a point r: xi = (r - c).e_x in [-W/2, W/2], s = (r - c).e_s in
[-L/2, L/2] (feed end at -L/2), n = (r - c).e_n (height above the plane).  The in-plane velocity
v1 = (v.e_x, v.e_s) and the normal velocity v2 = v.e_n use the absolute velocity, as EDEM does.
A bent deck ([TLIVS]: horizontal feed and discharge sections) given by ``deck.profile`` is
measured section by section: s is the arc length along the surface from its middle, n the
height above the nearest section, v1 and v2 use that section's axes (see :class:`Deck`).

Outcome of a particle (w.r.t. the top deck)
===========================================
The first of its events among {``passed_deck`` on deck 0, ``discharged`` from deck 0,
``left_domain``} at or before the accounting time decides it: ``passed`` (underflow),
``discharged`` (overflow, the product), ``left`` (lost); a fed particle with none of them is
``on_deck`` and must then be present in the accounting frame.  Later events (on the lower deck)
do not change it.  Mass is conserved to the last particle: fed = on_deck + passed + discharged
+ left, per species, in count and mass; any particle that vanished without an event, or is
present after it left, raises :class:`AccountingError`.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline import DOF_NAMES
from pipeline.stop_rule import EMPTY, FINAL
from pipeline.config import ConfigError

PRODUCT = "ginseng"   # default product: the species that should report to the overflow ([TLIVS])
FINES = "ccf"         # default fines: the species that should pass the top deck (coconut coir fibre)
EVENT_NAMES = ("passed_deck", "discharged", "left_domain")
OUTCOMES = ("on_deck", "passed", "discharged", "left")
RUN_DOFS = DOF_NAMES + ("coupled",)

PARTICLE_COLUMNS = ("time", "id", "x", "y", "z", "vx", "vy", "vz", "wx", "wy", "wz")
INFO_COLUMNS = ("id", "species", "mass", "size", "feed_time")
EVENT_COLUMNS = ("id", "event", "deck", "time", "x", "y", "z")


class AccountingError(ConfigError):
    """The recorded data do not conserve particles (a particle vanished or came back)."""


# ----------------------------------------------------------------------------- deck frame
@dataclass(frozen=True)
class Deck:
    """Top-deck geometry: length L and width W [m], inclination [deg], centre (3,) [m].

    ``profile`` (optional, (k, 2) [m]): the surface of a bent deck at rest as vertices (y, z)
    from the feed end to the discharge end ([TLIVS]: horizontal feed section, 15 deg middle,
    horizontal discharge section); the surface is x-independent and centred across at
    ``centre[0]``.  Without it the deck is the plane through ``centre`` inclined by
    ``inclination_deg`` (one straight segment of length L).  Deck coordinates are then taken
    section by section: s = arc length along the surface from its middle, n = height above the
    nearest section, velocity components along that section's e_s and e_n.
    """

    length: float
    width: float
    inclination_deg: float
    centre: np.ndarray = field(default_factory=lambda: np.zeros(3))
    bed_height: float = 0.1
    profile: np.ndarray | None = None
    periodic_width: bool = False   # a strip periodic across x: no lateral measures (NaN)

    def axes(self) -> np.ndarray:
        """Rows e_x, e_s, e_n (3, 3) of the inclined plane: across, down the slope, normal."""
        a = math.radians(self.inclination_deg)
        return np.array([[1.0, 0.0, 0.0], [0.0, math.cos(a), -math.sin(a)], [0.0, math.sin(a), math.cos(a)]])

    def vertices(self) -> np.ndarray:
        """Surface vertices (k, 2) (y, z) [m], feed end first."""
        if self.profile is not None:
            return np.asarray(self.profile, float)
        e_s = self.axes()[1, 1:]
        c = np.asarray(self.centre, float)[1:]
        return np.array([c - self.length / 2 * e_s, c + self.length / 2 * e_s])

    def _segments(self):
        v = self.vertices()
        d = np.diff(v, axis=0)
        seg_len = np.hypot(d[:, 0], d[:, 1])
        tangent = d / seg_len[:, None]
        normal = np.c_[-tangent[:, 1], tangent[:, 0]]     # tangent turned +90 deg: up for y -> discharge
        start = np.r_[0.0, np.cumsum(seg_len)[:-1]] - seg_len.sum() / 2   # arc length from the middle
        return v[:-1], seg_len, tangent, normal, start

    def _locate(self, points: np.ndarray):
        """Per point: segment index, arc length s and height n (beyond the ends: extended)."""
        p = np.asarray(points, float)[:, 1:]
        a, seg_len, tangent, normal, start = self._segments()
        rel = p[:, None, :] - a[None, :, :]                              # (N, k-1, 2)
        along = np.einsum("nkj,kj->nk", rel, tangent)
        lo = np.zeros_like(seg_len)
        hi = seg_len.copy()
        lo[0], hi[-1] = -np.inf, np.inf                                   # extend the end sections
        foot = np.clip(along, lo, hi)
        dist = np.hypot(*np.moveaxis(rel - foot[..., None] * tangent[None], -1, 0))
        k = np.argmin(dist, axis=1)
        idx = np.arange(len(p))
        s = start[k] + foot[idx, k]      # above a convex bend: the bend's own arc length
        n = np.einsum("nj,nj->n", rel[idx, k], normal[k])
        return k, s, n

    def to_deck(self, points: np.ndarray) -> np.ndarray:
        """Deck coordinates (xi, s, n) (N, 3) [m] of lab points (N, 3) [m]."""
        points = np.atleast_2d(np.asarray(points, float))
        if self.profile is None:
            return (points - self.centre) @ self.axes().T
        _, s, n = self._locate(points)
        return np.c_[points[:, 0] - self.centre[0], s, n]

    def vectors_to_deck(self, vectors: np.ndarray, points: np.ndarray | None = None) -> np.ndarray:
        """Deck components (v.e_x, v.e_s, v.e_n) (N, 3) of lab vectors (N, 3) attached at
        ``points`` (needed for a bent deck: each point uses its section's axes)."""
        vectors = np.atleast_2d(np.asarray(vectors, float))
        if self.profile is None:
            return vectors @ self.axes().T
        if points is None:
            raise ValueError("a bent deck needs the points the vectors are attached to")
        k, _, _ = self._locate(points)
        _, _, tangent, normal, _ = self._segments()
        vyz = vectors[:, 1:]
        return np.c_[vectors[:, 0], np.einsum("nj,nj->n", vyz, tangent[k]), np.einsum("nj,nj->n", vyz, normal[k])]

    def from_deck(self, coords: np.ndarray) -> np.ndarray:
        """Lab points (N, 3) [m] of deck coordinates (N, 3) [m] (inverse of :meth:`to_deck`)."""
        coords = np.atleast_2d(np.asarray(coords, float))
        if self.profile is None:
            return coords @ self.axes() + self.centre
        a, seg_len, tangent, normal, start = self._segments()
        k = np.clip(np.searchsorted(start, coords[:, 1], side="right") - 1, 0, len(seg_len) - 1)
        yz = a[k] + (coords[:, 1] - start[k])[:, None] * tangent[k] + coords[:, 2:3] * normal[k]
        return np.c_[coords[:, 0] + self.centre[0], yz]

    def section_axes(self, s: np.ndarray) -> np.ndarray:
        """Lab axes (N, 3, 3), rows e_x, e_s, e_n, of the section at arc length s [m]."""
        a, seg_len, tangent, normal, start = self._segments()
        k = np.clip(np.searchsorted(start, np.asarray(s, float), side="right") - 1, 0, len(seg_len) - 1)
        out = np.zeros((len(k), 3, 3))
        out[:, 0, 0] = 1.0
        out[:, 1, 1:], out[:, 2, 1:] = tangent[k], normal[k]
        return out


# ----------------------------------------------------------------------------- run folder
@dataclass(frozen=True)
class RunData:
    """A validated run folder: small tables in memory, frames read on demand."""

    folder: Path
    meta: dict
    deck: Deck
    info: pd.DataFrame          # particle_info, indexed by id
    events: pd.DataFrame
    frame_times: np.ndarray     # sorted unique output times [s]

    @property
    def dof(self) -> str:
        return self.meta["dof"]

    @property
    def duration(self) -> float:
        return float(self.meta["duration"])

    @property
    def motion(self):
        """The deck's motion (run.json ``motion``, a :class:`pipeline.motion.DeckMotion`), None if
        the run folder does not record it (then the deck counts as still)."""
        from pipeline.study import motion_from_dict

        m = self.meta.get("motion")
        return motion_from_dict(m) if isinstance(m, dict) else None

    def frames(self, times=None, t_min: float | None = None, t_max: float | None = None) -> pd.DataFrame:
        """Rows of particles.parquet at the given output times or in [t_min, t_max].

        Adds the deck coordinates ``xi, s, n`` [m], deck velocity components ``v_xi, v_s, v_n``
        [m/s], the same relative to the moving deck ``v_xi_rel, v_s_rel, v_n_rel`` [m/s] and the
        particle's ``species, mass, size``.
        """
        import pyarrow.dataset as ds

        path = self.folder / "particles.parquet"
        expr = None
        if times is not None:
            expr = ds.field("time").isin(list(np.asarray(times, float)))
        if t_min is not None:
            e = ds.field("time") >= float(t_min)
            expr = e if expr is None else expr & e
        if t_max is not None:
            e = ds.field("time") <= float(t_max)
            expr = e if expr is None else expr & e
        df = ds.dataset(path).to_table(filter=expr).to_pandas()
        _check_finite(df, PARTICLE_COLUMNS, path)
        dup = df.duplicated(["time", "id"])
        if dup.any():
            row = df[dup].iloc[0]
            raise ConfigError(str(path), f"particle {int(row['id'])} appears twice in the frame at t={row['time']:g} s")
        unknown = ~df["id"].isin(self.info.index)
        if unknown.any():
            raise ConfigError(str(path), f"column 'id': {int(df['id'][unknown].iloc[0])} is not in particle_info.parquet")
        return with_deck_frame(df, self.deck, self.info, self.motion)


def deck_point_velocity(motion, points: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Velocity [m/s] (n, 3) of the deck's material point at each of ``points`` (n, 3) [m] at
    its own time ``times`` (n,) [s]: u' + theta' x (r - centre), small rotations. Zero for
    ``motion`` None (a still deck)."""
    points = np.asarray(points, float)
    if motion is None:
        return np.zeros_like(points)
    qd = motion.velocity(np.asarray(times, float))
    return qd[:, :3] + np.cross(qd[:, 3:], points - np.asarray(motion.centre, float))


def with_deck_frame(df: pd.DataFrame, deck: Deck, info: pd.DataFrame, motion=None) -> pd.DataFrame:
    """``df`` (particles.parquet rows) plus deck coordinates, absolute and deck-relative velocity
    components (``motion``: the deck's :class:`pipeline.motion.DeckMotion`, None = still) and
    particle properties."""
    out = df.copy()
    pos = out[["x", "y", "z"]].to_numpy()
    q = deck.to_deck(pos)
    vel = out[["vx", "vy", "vz"]].to_numpy()
    v = deck.vectors_to_deck(vel, pos)
    rel = deck.vectors_to_deck(vel - deck_point_velocity(motion, pos, out["time"].to_numpy()), pos)
    out["xi"], out["s"], out["n"] = q[:, 0], q[:, 1], q[:, 2]
    out["v_xi"], out["v_s"], out["v_n"] = v[:, 0], v[:, 1], v[:, 2]
    out["v_xi_rel"], out["v_s_rel"], out["v_n_rel"] = rel[:, 0], rel[:, 1], rel[:, 2]
    props = info.loc[out["id"].to_numpy(), ["species", "mass", "size"]]
    for col in ("species", "mass", "size"):
        out[col] = props[col].to_numpy()
    return out


def _check_columns(df: pd.DataFrame, columns, path: Path) -> None:
    for col in columns:
        if col not in df.columns:
            raise ConfigError(str(path), f"column '{col}' is missing (expected {', '.join(columns)})")


def _check_finite(df: pd.DataFrame, columns, path: Path) -> None:
    for col in columns:
        if col in ("species", "event"):
            continue
        if not pd.api.types.is_numeric_dtype(df[col]) or pd.api.types.is_bool_dtype(df[col]):
            raise ConfigError(str(path), f"column '{col}' must be numeric, got {df[col].dtype}")
        bad = ~np.isfinite(df[col].to_numpy(float))
        if bad.any():
            raise ConfigError(str(path), f"column '{col}' has {int(bad.sum())} non-finite values (first in row {int(np.argmax(bad))})")


def _read_parquet(path: Path, columns) -> pd.DataFrame:
    if not path.is_file():
        raise ConfigError(str(path), "file not found")
    try:
        df = pd.read_parquet(path)
    except Exception as exc:  # pyarrow raises several types for a corrupt file
        raise ConfigError(str(path), f"not a readable Parquet file ({type(exc).__name__})") from None
    _check_columns(df, columns, path)
    return df


def _parse_meta(path: Path) -> tuple[dict, Deck]:
    if not path.is_file():
        raise ConfigError(str(path), "file not found")
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ConfigError(str(path), f"not valid JSON (line {exc.lineno})") from None
    if not isinstance(meta, dict):
        raise ConfigError(str(path), "must hold a JSON object")
    key = f"{path}:"
    if meta.get("dof") not in RUN_DOFS:
        raise ConfigError(key + "dof", f"must be one of {', '.join(RUN_DOFS)}, got {meta.get('dof')!r}")
    dur = meta.get("duration")
    if isinstance(dur, bool) or not isinstance(dur, (int, float)) or not dur > 0:
        raise ConfigError(key + "duration", f"must be a positive number [s], got {dur!r}")
    d = meta.get("deck")
    if not isinstance(d, dict):
        raise ConfigError(key + "deck", "missing (a mapping with length, width, inclination_deg)")

    def num(name, positive=True, default=None):
        v = d.get(name, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or (positive and v <= 0):
            raise ConfigError(f"{key}deck.{name}", f"must be a {'positive ' if positive else ''}number, got {v!r}")
        return float(v)

    centre = d.get("centre", [0.0, 0.0, 0.0])
    if not (isinstance(centre, list) and len(centre) == 3 and all(isinstance(c, (int, float)) for c in centre)):
        raise ConfigError(f"{key}deck.centre", f"must be a list of 3 numbers [m], got {centre!r}")
    profile = d.get("profile")
    if profile is not None:
        ok = (isinstance(profile, list) and len(profile) >= 2
              and all(isinstance(v, list) and len(v) == 2 and all(isinstance(c, (int, float)) for c in v) for v in profile))
        if not ok:
            raise ConfigError(f"{key}deck.profile", "must be a list of at least 2 [y, z] vertices [m]")
        profile = np.array(profile, float)
        if (np.diff(profile[:, 0]) <= 0).any():
            raise ConfigError(f"{key}deck.profile", "y must increase from the feed end to the discharge end")
        arc = float(np.hypot(*np.diff(profile, axis=0).T).sum())
        if abs(arc - num("length")) > 1e-6 * arc:
            raise ConfigError(f"{key}deck.length", f"{num('length'):g} m differs from the profile's arc length {arc:.6g} m")
    periodic = d.get("periodic_width", False)
    if not isinstance(periodic, bool):
        raise ConfigError(f"{key}deck.periodic_width", f"must be true or false, got {periodic!r}")
    deck = Deck(num("length"), num("width"), num("inclination_deg", positive=False), np.array(centre, float),
                num("bed_height", default=0.1), profile, periodic)
    return meta, deck


def load_run(folder: str | Path) -> RunData:
    """Validate a run folder (see the module docstring) and load its small tables.

    Raises
    ------
    ConfigError
        naming the file and column (or run.json key) and what is wrong.
    """
    import pyarrow.parquet as pq

    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError(str(folder), "run folder not found")
    meta, deck = _parse_meta(folder / "run.json")

    ipath = folder / "particle_info.parquet"
    info = _read_parquet(ipath, INFO_COLUMNS)
    _check_finite(info, [c for c in INFO_COLUMNS if c != "species"], ipath)
    if not info["species"].map(lambda s: isinstance(s, str) and s != "").all():
        raise ConfigError(str(ipath), "column 'species' must hold non-empty strings")
    if info["id"].duplicated().any():
        raise ConfigError(str(ipath), f"column 'id': {int(info['id'][info['id'].duplicated()].iloc[0])} appears twice")
    for col in ("mass", "size"):
        if (info[col] <= 0).any():
            raise ConfigError(str(ipath), f"column '{col}' must be positive")
    if (info["feed_time"] < 0).any():
        raise ConfigError(str(ipath), "column 'feed_time' must not be negative")
    info = info.set_index("id", drop=False)

    epath = folder / "events.parquet"
    events = _read_parquet(epath, EVENT_COLUMNS)
    _check_finite(events, [c for c in EVENT_COLUMNS if c != "event"], epath)
    bad = ~events["event"].isin(EVENT_NAMES)
    if bad.any():
        raise ConfigError(str(epath), f"column 'event': {events['event'][bad].iloc[0]!r} is not one of {', '.join(EVENT_NAMES)}")
    unknown = ~events["id"].isin(info.index)
    if unknown.any():
        raise ConfigError(str(epath), f"column 'id': {int(events['id'][unknown].iloc[0])} is not in particle_info.parquet")
    deck_col = events["deck"].to_numpy(float)
    if (deck_col != np.round(deck_col)).any():
        raise ConfigError(str(epath), "column 'deck' must hold integers")
    on_deck_event = events["event"].isin(["passed_deck", "discharged"]).to_numpy()
    if (deck_col[on_deck_event] < 0).any():
        raise ConfigError(str(epath), "column 'deck': passed_deck and discharged need a deck >= 0")
    if (deck_col[~on_deck_event] != -1).any():
        raise ConfigError(str(epath), "column 'deck': left_domain events have deck -1")
    if events.duplicated(["id", "event", "deck"]).any():
        row = events[events.duplicated(["id", "event", "deck"])].iloc[0]
        raise ConfigError(str(epath), f"particle {int(row['id'])} has two '{row['event']}' events on deck {int(row['deck'])}")
    early = events["time"].to_numpy() < info.loc[events["id"].to_numpy(), "feed_time"].to_numpy() - 1e-12
    if early.any():
        raise ConfigError(str(epath), f"column 'time': particle {int(events['id'][early].iloc[0])} has an event before its feed_time")

    ppath = folder / "particles.parquet"
    if not ppath.is_file():
        raise ConfigError(str(ppath), "file not found")
    try:
        schema = pq.read_schema(ppath)
    except Exception as exc:  # pyarrow raises several types for a corrupt file
        raise ConfigError(str(ppath), f"not a readable Parquet file ({type(exc).__name__})") from None
    for col in PARTICLE_COLUMNS:
        if col not in schema.names:
            raise ConfigError(str(ppath), f"column '{col}' is missing (expected {', '.join(PARTICLE_COLUMNS)})")
    times = pq.read_table(ppath, columns=["time"]).column("time").to_numpy()
    if len(times) == 0:
        raise ConfigError(str(ppath), "holds no rows")
    times = np.unique(times)
    end = float(meta.get("duration", times[-1]))
    if meta.get("stop_reason") == EMPTY and end > times[-1] + 1e-9:
        # the run stopped at an output time with no particle left anywhere: that frame has no
        # rows, but the events up to it count (the last discharges happen after the last rows)
        times = np.append(times, end)
    return RunData(folder, meta, deck, info, events.reset_index(drop=True), times)


# ----------------------------------------------------------------------------- writing a run folder
class FrameWriter:
    """Stream frames into ``folder/particles.parquet`` for the DEM side (the binding format).

    Rows go to a hidden temporary file in the same folder; :meth:`close` (or leaving the
    ``with`` block normally) moves it into place with ``os.replace``, so a run interrupted
    before the end leaves no half-written ``particles.parquet``; an exception discards it.
    """

    def __init__(self, folder: str | Path):
        import pyarrow as pa

        self.path = Path(folder) / "particles.parquet"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=".particles.", suffix=".tmp")
        os.close(fd)
        self._tmp = Path(tmp)
        self._schema = pa.schema([("time", pa.float64()), ("id", pa.int64())]
                                 + [(c, pa.float64()) for c in PARTICLE_COLUMNS[2:]])
        self._writer = None
        self.rows = 0

    def write(self, time: float, ids, position, velocity, angular_velocity) -> None:
        """One frame: ids (N,), position (N, 3) [m], velocity (N, 3) [m/s], angular velocity (N, 3) [rad/s]."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        ids = np.asarray(ids, np.int64)
        cols = {"time": np.full(len(ids), float(time)), "id": ids}
        for name, arr in (("x", position), ("vx", velocity), ("wx", angular_velocity)):
            arr = np.asarray(arr, float).reshape(len(ids), 3)
            base = PARTICLE_COLUMNS.index(name)
            for k in range(3):
                cols[PARTICLE_COLUMNS[base + k]] = arr[:, k]
        if self._writer is None:
            self._writer = pq.ParquetWriter(self._tmp, self._schema)
        self._writer.write_table(pa.table(cols, schema=self._schema))
        self.rows += len(ids)

    def close(self) -> Path:
        """Finish the file and move it into place atomically."""
        if self._writer is None:
            raise ConfigError(str(self.path), "no frame was written")
        self._writer.close()
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(self._tmp, 0o666 & ~umask)   # mkstemp made it private; a result file is not
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        """Discard what was written."""
        if self._writer is not None:
            self._writer.close()
        self._tmp.unlink(missing_ok=True)

    def __enter__(self):
        return self

    def __exit__(self, kind, value, tb):
        if kind is None:
            self.close()
        else:
            self.abort()
        return False


def write_run_tables(folder: str | Path, info: pd.DataFrame, events: pd.DataFrame, meta: dict) -> list[Path]:
    """Write ``particle_info.parquet``, ``events.parquet`` and ``run.json`` atomically (the
    columns of the module docstring, in that order; extra columns are refused)."""
    from pipeline import output

    folder = Path(folder)
    for frame, cols, name in ((info, INFO_COLUMNS, "particle_info.parquet"), (events, EVENT_COLUMNS, "events.parquet")):
        _check_columns(frame, cols, folder / name)
        extra = [c for c in frame.columns if c not in cols]
        if extra:
            raise ConfigError(str(folder / name), f"column '{extra[0]}' is not part of the format")
    events = events[list(EVENT_COLUMNS)].astype({"id": "int64", "deck": "int64", "time": "float64"})
    return [output.write_parquet(folder / "particle_info.parquet", info[list(INFO_COLUMNS)]),
            output.write_parquet(folder / "events.parquet", events),
            output.write_json(folder / "run.json", meta)]


def nearest_frame_times(run: RunData, times) -> np.ndarray:
    """The output times nearest to each requested time [s]."""
    ft = run.frame_times
    idx = np.clip(np.searchsorted(ft, np.asarray(times, float)), 1, len(ft) - 1) if len(ft) > 1 else np.zeros(len(times), int)
    if len(ft) > 1:
        left, right = ft[idx - 1], ft[idx]
        idx = np.where(np.abs(np.asarray(times) - left) <= np.abs(right - np.asarray(times)), idx - 1, idx)
    return ft[idx]


# ----------------------------------------------------------------------------- accounting
@dataclass(frozen=True)
class Accounting:
    """Outcome of every fed particle at time ``t_end``.

    ``table``: one row per fed particle: ``id, species, mass [kg], size [m], feed_time [s],
    outcome`` (one of OUTCOMES), ``outcome_time [s]`` (NaN on deck), ``residence_time [s]``
    (outcome_time - feed_time; NaN on deck), ``x, y, z [m]`` where the outcome happened.
    ``balance``: per species and ``all``: fed, on_deck, passed, discharged, left as
    ``count`` and ``mass [kg]`` columns, and ``mass_residual [kg]`` = fed - sum of the four.
    """

    t_end: float
    table: pd.DataFrame
    balance: pd.DataFrame

    def mass(self, outcome: str | None = None, species: str | None = None) -> float:
        """Mass [kg] of the fed particles with this outcome (all if None) and species."""
        t = self.table
        sel = np.ones(len(t), bool)
        if outcome is not None:
            sel &= (t["outcome"] == outcome).to_numpy()
        if species is not None:
            sel &= (t["species"] == species).to_numpy()
        return float(t["mass"].to_numpy()[sel].sum())


def classify(info: pd.DataFrame, events: pd.DataFrame, present_ids, t_end: float, where: str = "run") -> Accounting:
    """Per-particle accounting from the tables (pure function; see the module docstring).

    Parameters
    ----------
    info : particle_info rows (id, species, mass, size, feed_time)
    events : events rows
    present_ids : ids in the frame at ``t_end``
    t_end : accounting time [s] (an output time)

    Raises
    ------
    AccountingError
        if a fed particle is neither present nor has an outcome event, or a particle is
        present after leaving, or a present particle was never fed by t_end.
    """
    info = info.reset_index(drop=True)
    fed = info[info["feed_time"] <= t_end].set_index("id", drop=False)
    ev = events[events["time"] <= t_end]
    terminal = ev[((ev["event"] == "passed_deck") & (ev["deck"] == 0))
                  | ((ev["event"] == "discharged") & (ev["deck"] == 0))
                  | (ev["event"] == "left_domain")]
    # at one check time, passing or discharge decides before left_domain (a particle through the
    # lowest deck gets both at once: pipeline.accounting)
    rank = terminal["event"].map({"passed_deck": 0, "discharged": 1, "left_domain": 2})
    first = (terminal.assign(_rank=rank).sort_values(["time", "_rank"], kind="stable")
             .drop_duplicates("id", keep="first").drop(columns="_rank").set_index("id"))
    present = pd.Index(np.asarray(present_ids)).unique()

    stray = present.difference(fed.index)
    if len(stray):
        raise AccountingError(where, f"particle {int(stray[0])} is in the frame at t={t_end:g} s but was not fed by then "
                                     f"({len(stray)} such particles)")
    removed = ev[ev["event"].isin(["discharged", "left_domain"]) & (ev["time"] < t_end - 1e-12)]
    back = present.intersection(pd.Index(removed["id"]))
    if len(back):
        pid = int(back[0])
        e = removed[removed["id"] == pid].iloc[0]
        raise AccountingError(where, f"particle {pid} is still in the frame at t={t_end:g} s after its "
                                     f"'{e['event']}' event at t={e['time']:g} s ({len(back)} such particles)")
    missing = fed.index.difference(present).difference(first.index)
    if len(missing):
        m = fed.loc[missing]
        ids = ", ".join(str(int(i)) for i in missing[:10])
        raise AccountingError(where, f"mass not conserved: {len(missing)} fed particles ({m['mass'].sum():.6g} kg; "
                                     f"ids {ids}{' ...' if len(missing) > 10 else ''}) vanished without an event by t={t_end:g} s")

    table = fed[["id", "species", "mass", "size", "feed_time"]].reset_index(drop=True)
    ids = table["id"].to_numpy()
    has = np.isin(ids, first.index.to_numpy())
    outcome = np.full(len(table), "on_deck", dtype=object)
    names = {"passed_deck": "passed", "discharged": "discharged", "left_domain": "left"}
    sub = first.reindex(ids)
    outcome[has] = sub["event"].to_numpy()[has]
    outcome[has] = [names[e] for e in outcome[has]]
    table["outcome"] = outcome
    table["outcome_time"] = sub["time"].to_numpy()
    table["residence_time"] = table["outcome_time"] - table["feed_time"]
    for c in ("x", "y", "z"):
        table[c] = sub[c].to_numpy()
    return Accounting(float(t_end), table, _balance(table, where))


def _balance(table: pd.DataFrame, where: str) -> pd.DataFrame:
    rows = []
    for sp in sorted(table["species"].unique()) + ["all"]:
        t = table if sp == "all" else table[table["species"] == sp]
        row = {"species": sp, "fed count": len(t), "fed mass [kg]": float(t["mass"].sum())}
        total_n, total_m = 0, 0.0
        for o in OUTCOMES:
            s = t[t["outcome"] == o]
            row[f"{o} count"] = len(s)
            row[f"{o} mass [kg]"] = float(s["mass"].sum())
            total_n += len(s)
            total_m += float(s["mass"].sum())
        row["mass_residual [kg]"] = row["fed mass [kg]"] - total_m
        if total_n != row["fed count"] or abs(row["mass_residual [kg]"]) > 1e-9 * max(row["fed mass [kg]"], 1e-300):
            raise AccountingError(where, f"mass not conserved for {sp}: fed {row['fed mass [kg]']:.9g} kg != "
                                         f"on deck + passed + discharged + left = {total_m:.9g} kg")
        rows.append(row)
    return pd.DataFrame(rows)


def account(run: RunData, t_end: float | None = None) -> Accounting:
    """Accounting of a run at output time ``t_end`` (default: its last frame)."""
    t = run.frame_times[-1] if t_end is None else float(nearest_frame_times(run, [t_end])[0])
    if t_end is not None and abs(t - t_end) > 1e-9 * max(1.0, abs(t_end)):
        raise ConfigError("t_end", f"{t_end:g} s is not an output time of {run.folder} (nearest {t:g} s)")
    import pyarrow.dataset as ds

    ids = ds.dataset(run.folder / "particles.parquet").to_table(
        columns=["id"], filter=ds.field("time") == float(t)).column("id").to_numpy()
    if len(np.unique(ids)) != len(ids):
        raise AccountingError(str(run.folder / "particles.parquet"), f"a particle appears twice in the frame at t={t:g} s")
    return classify(run.info, run.events, ids, t, str(run.folder / "events.parquet"))


def residence_summary(acc: Accounting) -> pd.DataFrame:
    """Residence-time distribution (feed to outcome) per species and outcome: count, mean,
    10 %, 50 % (median) and 90 % quantiles, min, max [s]. Particles still on the deck have no
    residence time yet and are not counted (the ``on_deck`` share is in the balance)."""
    columns = ["species", "outcome", "count", "mean [s]", "p10 [s]", "median [s]", "p90 [s]", "min [s]", "max [s]"]
    t = acc.table[acc.table["outcome"] != "on_deck"]
    if t.empty:
        return pd.DataFrame(columns=columns)
    g = t.groupby(["species", "outcome"])["residence_time"]
    out = pd.DataFrame({"count": g.size(), "mean [s]": g.mean(), "p10 [s]": g.quantile(0.1),
                        "median [s]": g.median(), "p90 [s]": g.quantile(0.9),
                        "min [s]": g.min(), "max [s]": g.max()}).reset_index()
    return out[columns]


def deck_summary(info: pd.DataFrame, events: pd.DataFrame, t_end: float) -> pd.DataFrame:
    """Every deck's events up to ``t_end``: columns ``deck, event, species, count, mass [kg]``
    (which particles passed or left which deck; the lower decks included)."""
    ev = events[events["time"] <= t_end]
    props = info.set_index("id", drop=False).loc[ev["id"].to_numpy(), ["species", "mass"]]
    ev = ev.assign(species=props["species"].to_numpy(), mass=props["mass"].to_numpy())
    g = ev.groupby(["deck", "event", "species"])["mass"]
    out = pd.DataFrame({"count": g.size(), "mass [kg]": g.sum()}).reset_index()
    return out.astype({"deck": int})


def passage_profile(acc: Accounting, deck: Deck, bins: int = 15) -> pd.DataFrame:
    """Where along the top deck the material passed: mass through the top deck per unit
    length [kg/m] in ``bins`` equal slices of s, per species, from the events' positions."""
    t = acc.table[acc.table["outcome"] == "passed"]
    edges = np.linspace(-deck.length / 2, deck.length / 2, bins + 1)
    out = pd.DataFrame({"s_start [m]": edges[:-1], "s_end [m]": edges[1:]})
    s_pos = deck.to_deck(t[["x", "y", "z"]].to_numpy())[:, 1] if len(t) else np.zeros(0)
    for sp in sorted(acc.table["species"].unique()):
        sel = (t["species"] == sp).to_numpy()
        m, _ = np.histogram(np.clip(s_pos[sel], edges[0], edges[-1]), bins=edges, weights=t["mass"].to_numpy()[sel])
        out[f"{sp} [kg/m]"] = m / (edges[1] - edges[0])
    return out


# ----------------------------------------------------------------------------- separation
@dataclass(frozen=True)
class Separation:
    """Screening measures of the top deck as a two-product separation (masses in kg, ratios [-]).

    Overflow O = ``discharged`` from the top deck (the product), underflow U = ``passed`` the
    top deck, F = fed by t_end.  The product (the study's ``report.product``, ginseng in
    [TLIVS]) is the coarse species that should ride over the deck, the fines (``report.fines``,
    coconut coir fibre in [TLIVS]) the species that should pass its apertures.

    recovery      eta = m_s / M, [TLIVS] Eq. 57, with m_s = product mass discharged over the
                  discharge end of the top deck (the screened-out product) and M = product mass
                  fed.  Product still on the deck at t_end counts as not recovered.
    fines_removal fines mass through the top deck / fines mass fed.
    purity        product mass fraction of the overflow, m_pO / (m_pO + m_fO) (NaN if empty).
    newton        Newton efficiency (H. W. & W. H. Newton, "A study of classifications",
                  Rock Products 1932; the screening form in Wills' Mineral Processing
                  Technology): fraction of the coarse (product) reporting to the coarse
                  product + fraction of the fines reporting to the fine product - 1
                  = eta + fines_removal - 1, in [-1, 1]; material still on the deck or lost
                  counts as misplaced for both.
    hancock       Hancock (Hancock-Luyken) separation efficiency, as given in Wills'
                  Mineral Processing Technology, Ch. 1 (after N. F. Schulz, "Separation
                  efficiency", Trans. SME-AIME 247, 1970): SE = C m (c - f) / ((m - f) f)
                  with C = O/F the overflow mass yield, c and f the product grades of the
                  overflow and the feed and m = 1 the grade of pure product; algebraically
                  R_p(O) - R_f(O), product minus fines recovery to the overflow.  Newton and
                  Hancock agree when all fed material has left through O or U;
                  newton - hancock = -(fines still on the deck or lost) / fines fed.
    """

    product_fed: float
    product_overflow: float
    product_underflow: float
    fines_fed: float
    fines_overflow: float
    fines_underflow: float
    recovery: float
    fines_removal: float
    purity: float
    newton: float
    hancock: float

    def as_dict(self) -> dict:
        return {k: float(v) for k, v in self.__dict__.items()}


def separation(acc: Accounting, product: str = PRODUCT, fines: str = FINES) -> Separation:
    """Recovery ([TLIVS] Eq. 57), fines removal, purity, Newton and Hancock efficiency of the
    ``product`` and ``fines`` species."""
    pf = acc.mass(None, product)
    po, pu = acc.mass("discharged", product), acc.mass("passed", product)
    ff = acc.mass(None, fines)
    fo, fu = acc.mass("discharged", fines), acc.mass("passed", fines)
    nan = float("nan")
    recovery = po / pf if pf > 0 else nan
    removal = fu / ff if ff > 0 else nan
    purity = po / (po + fo) if po + fo > 0 else nan
    newton = recovery + removal - 1.0
    feed = pf + ff
    f = pf / feed if feed > 0 else nan           # feed grade
    C = (po + fo) / feed if feed > 0 else nan    # overflow mass yield
    c = purity
    m = 1.0
    if not 0 < f < 1:
        hancock = nan          # a one-species feed has no separation to measure
    elif po + fo == 0:
        hancock = 0.0          # nothing in the overflow: C = 0
    else:
        hancock = C * m * (c - f) / ((m - f) * f)
    return Separation(pf, po, pu, ff, fo, fu, recovery, removal, purity, newton, hancock)


def passage_hazard(acc: Accounting, species: str, window=None) -> float:
    """Passage rate constant k_p [1/s] of one species through the top deck (competing risks).

    A particle on the deck leaves it in one of several competing ways: through an aperture,
    over the discharge end, or out of the domain. With first-order kinetics each has its own
    constant hazard, dM/dt = -(k_p + k_d + k_l) M (screening kinetics, e.g. Standish 1985,
    Powder Technol. 43:165). The maximum-likelihood estimate of the passage hazard counts only
    passages against the time at risk:

        k_p = sum_i m_i [passed in window]_i / sum_i m_i tau_i,

    tau_i the time particle i spent on the deck within ``window`` = (t1, t2) [s] (from the later
    of t1 and its feed time to the earlier of t2 and its outcome time), mass-weighted.
    Default window: the second half of the run (after the charge has landed). NaN when the
    species has no time at risk in the window.
    """
    t1, t2 = window if window is not None else (acc.t_end / 2, acc.t_end)
    if not t2 > t1:
        raise ConfigError("window", f"needs t2 > t1, got {t1!r}, {t2!r}")
    t = acc.table[acc.table["species"] == species]
    out = t["outcome_time"].to_numpy(float)
    out = np.where(np.isnan(out), np.inf, out)                    # on the deck at t_end
    at_risk = np.clip(np.minimum(out, t2) - np.maximum(t["feed_time"].to_numpy(float), t1), 0.0, None)
    m = t["mass"].to_numpy(float)
    passed = (t["outcome"].to_numpy() == "passed") & (out > t1) & (out <= t2)
    exposure = float(np.sum(m * at_risk))
    return float(np.sum(m[passed])) / exposure if exposure > 0 else float("nan")


def outcome_curve(acc: Accounting, species: str, outcome: str, times) -> np.ndarray:
    """Share of a species' fed mass with ``outcome`` by each time: m_outcome(t) / m_fed(t) [-].

    For ``outcome="discharged"`` of the product this is eta(t) ([TLIVS] Eq. 57 at every t);
    for ``"passed"`` of the fines their passage curve. ``times`` [s] (k,) -> (k,); NaN where
    nothing of the species was fed by t.
    """
    t = acc.table[acc.table["species"] == species]
    times = np.asarray(times, float)
    m = t["mass"].to_numpy(float)
    fed = np.sum(m[None, :] * (t["feed_time"].to_numpy(float)[None, :] <= times[:, None]), axis=1)
    when = np.where(t["outcome"].to_numpy() == outcome, t["outcome_time"].to_numpy(float), np.inf)
    done = np.sum(m[None, :] * (when[None, :] <= times[:, None]), axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(fed > 0, done / fed, np.nan)


def time_to_fraction(acc: Accounting, species: str, outcome: str, fraction: float) -> float:
    """First time [s] at which ``outcome_curve`` reaches ``fraction`` (T50, T90 of the product's
    discharge); NaN when the run ended before. Exact at the event times (check-interval resolution)."""
    t = acc.table[(acc.table["species"] == species) & (acc.table["outcome"] == outcome)]
    candidates = np.unique(t["outcome_time"].to_numpy(float))
    if not len(candidates):
        return float("nan")
    reached = outcome_curve(acc, species, outcome, candidates) >= fraction - 1e-12
    return float(candidates[np.argmax(reached)]) if reached.any() else float("nan")


def curves(acc: Accounting, product: str, fines: str, points: int = 201) -> pd.DataFrame:
    """eta(t) of the product and the fines' passage curve on ``points`` times from 0 to t_end:
    columns ``time [s]``, ``product_recovery [-]``, ``fines_passage [-]``."""
    times = np.linspace(0.0, acc.t_end, points)
    return pd.DataFrame({"time [s]": times, "product_recovery [-]": outcome_curve(acc, product, "discharged", times),
                         "fines_passage [-]": outcome_curve(acc, fines, "passed", times)})


def passage_rate(acc: Accounting, bin_s: float, outcome: str = "passed", t_max: float | None = None) -> pd.DataFrame:
    """Mass rate of one outcome over time, per species, in bins of ``bin_s`` [s].

    Returns columns ``t_start [s], t_end [s]``, then per species ``<sp> [kg/s]`` (mass with that
    outcome in the bin / bin_s) and ``<sp> cumulative [kg]``.
    """
    if not bin_s > 0:
        raise ConfigError("bin_s", f"must be positive, got {bin_s!r}")
    t_max = acc.t_end if t_max is None else t_max
    n = max(1, int(math.ceil(t_max / bin_s - 1e-9)))
    edges = np.arange(n + 1) * bin_s
    out = pd.DataFrame({"t_start [s]": edges[:-1], "t_end [s]": edges[1:]})
    t = acc.table[acc.table["outcome"] == outcome]
    for sp in sorted(acc.table["species"].unique()):
        s = t[t["species"] == sp]
        m, _ = np.histogram(s["outcome_time"], bins=edges, weights=s["mass"])
        out[f"{sp} [kg/s]"] = m / bin_s
        out[f"{sp} cumulative [kg]"] = np.cumsum(m)
    return out


# ----------------------------------------------------------------------------- bed distribution
def bed(frames: pd.DataFrame, deck: Deck) -> pd.DataFrame:
    """Rows of frames (with deck coordinates) that lie in the bed on the top deck.

    A particle is in the bed when its centre is over the deck (|xi| <= W/2, |s| <= L/2) and
    0 <= n <= ``deck.bed_height`` (above the plane: not yet through an aperture; below the
    cut-off: not still falling from the feed).
    """
    sel = ((frames["xi"].abs() <= deck.width / 2) & (frames["s"].abs() <= deck.length / 2)
           & (frames["n"] >= 0) & (frames["n"] <= deck.bed_height))
    return frames[sel]


def _wmean(v, w) -> float:
    w = np.asarray(w, float)
    return float(np.sum(np.asarray(v, float) * w) / np.sum(w)) if np.sum(w) > 0 else float("nan")


def _contrast(rho_a: float, rho_b: float) -> float:
    return (rho_a - rho_b) / (rho_a + rho_b) if rho_a + rho_b > 0 else float("nan")


def lateral_spread(b: pd.DataFrame, deck: Deck) -> float:
    """x finding, "x-translation makes MMs evenly distributed along the width" ([TLIVS] Fig. 8).

    S_x = sigma_xi / (W / sqrt 12) [-]: the mass-weighted standard deviation of the position
    across the deck over that of a uniform spread across the full width W.  1 = spread evenly
    across the width, 0 = all in one lane, sqrt 3 = all against the side plates.  NaN (not
    applicable) on a periodic width: there is no side to spread towards.
    """
    if deck.periodic_width:
        return float("nan")
    w = b["mass"].to_numpy()
    mean = _wmean(b["xi"], w)
    return math.sqrt(_wmean((b["xi"] - mean) ** 2, w)) / (deck.width / math.sqrt(12.0))


def transport_speed(b: pd.DataFrame) -> float:
    """y finding, "y-translation mainly increases the velocity of MMs" ([TLIVS] Fig. 9).

    Mass-weighted mean velocity of the bed particles down the slope relative to the deck,
    (v - v_deck).e_s [m/s]: how fast the material travels over the deck. The absolute velocity
    would carry the deck's own oscillating velocity at the sampled phases (a deck vibrating
    without any transport would show a "speed"); :func:`drift_speed`, from displacements, is
    a second estimate.
    """
    return _wmean(b["v_s_rel"], b["mass"])


def drift_speed(b: pd.DataFrame) -> float:
    """Mean transport velocity down the deck from displacements [m/s].

    Mass-weighted mean of (s(t2) - s(t1)) / (t2 - t1) over the particles that are in the bed at
    two consecutive frames t1 < t2 of ``b``.  Unlike :func:`transport_speed` it does not see the
    deck's own oscillation when the frames sample the same vibration phase (an output interval
    of a whole number of periods): that phase's displacement cancels.  NaN with < 2 frames.
    """
    times = np.unique(b["time"].to_numpy())
    num = den = 0.0
    for t1, t2 in zip(times[:-1], times[1:]):
        a = b[b["time"] == t1][["id", "s", "mass"]]
        c = b[b["time"] == t2][["id", "s"]]
        j = a.merge(c, on="id", suffixes=("_1", "_2"))
        if len(j):
            num += float(np.sum(j["mass"] * (j["s_2"] - j["s_1"]) / (t2 - t1)))
            den += float(j["mass"].sum())
    return num / den if den > 0 else float("nan")


def stratification(b: pd.DataFrame, product: str = PRODUCT, fines: str = FINES) -> float:
    """z finding, "z-translation mainly causes MMs to stratify" ([TLIVS] Fig. 10).

    Delta = <n - d/2>_product - <n - d/2>_fines [m]: mass-weighted mean height of the particles'
    undersides (centre height above the deck plane minus half the equivalent diameter), product
    (ginseng) minus fines (CCF).  Particles lying side by side on the deck give 0; CCF under ginseng gives > 0
    (about the thickness of the CCF layer beneath the roots).  A root lying flat is thinner
    than its equivalent sphere, so side-by-side roots give slightly < 0: the measure errs
    against finding stratification.  NaN if either species is absent from the bed.
    """
    g, c = b[b["species"] == product], b[b["species"] == fines]
    if g.empty or c.empty:
        return float("nan")
    return _wmean(g["n"] - g["size"] / 2, g["mass"]) - _wmean(c["n"] - c["size"] / 2, c["mass"])


def middle_accumulation(b: pd.DataFrame, deck: Deck) -> float:
    """rx finding, "rotation about x stacks MMs in the middle of the screen" ([TLIVS] Fig. 11).

    C_rx = (rho_mid - rho_ends) / (rho_mid + rho_ends) [-], with rho the bed mass per deck area
    in the middle third of the length (|s| < L/6) and in the two end thirds.  0 = uniform along
    the deck, > 0 = accumulated in the middle, 1 = only in the middle.
    """
    m = b["mass"].to_numpy()
    mid = np.abs(b["s"].to_numpy()) < deck.length / 6
    area = deck.width * deck.length
    return _contrast(m[mid].sum() / (area / 3), m[~mid].sum() / (2 * area / 3))


def side_concentration(b: pd.DataFrame, deck: Deck) -> float:
    """ry finding, "material clings to the side plates, U-shaped free zone in the middle" (Fig. 12).

    C_ry = (rho_side - rho_mid) / (rho_side + rho_mid) [-], with rho the bed mass per deck area in
    the outer quarters of the width (|xi| >= W/4, both sides) and the middle half.  0 = uniform
    across the deck, > 0 = pushed to the side plates, 1 = empty middle.  NaN (not applicable)
    on a periodic width: no side plates, every x alike.
    """
    if deck.periodic_width:
        return float("nan")
    m = b["mass"].to_numpy()
    side = np.abs(b["xi"].to_numpy()) >= deck.width / 4
    return _contrast(m[side].sum(), m[~side].sum())  # equal areas L*W/2 each


def annularity(b: pd.DataFrame, deck: Deck) -> float:
    """rz finding, "an annular structure centred on the centre of the screen" ([TLIVS] Fig. 13).

    Radial distribution about the deck centre within the largest inscribed circle, radius
    R = min(W, L)/2: C_rz = (rho_ring - rho_disk) / (rho_ring + rho_disk) [-] with rho the bed
    mass per area in the ring R/3 <= r <= R and the central disk r < R/3, r = sqrt(xi^2 + s^2).
    0 = uniform, > 0 = a ring around a sparser centre, 1 = empty centre; < 0 = heaped centre.
    NaN (not applicable) on a periodic width: the strip has no centre across x.
    """
    if deck.periodic_width:
        return float("nan")
    R = min(deck.width, deck.length) / 2
    r = np.hypot(b["xi"].to_numpy(), b["s"].to_numpy())
    m = b["mass"].to_numpy()
    disk, ring = r < R / 3, (r >= R / 3) & (r <= R)
    return _contrast(m[ring].sum() / (math.pi * R**2 * 8 / 9), m[disk].sum() / (math.pi * R**2 / 9))


MEASURES = {
    # column name: (DOF whose [TLIVS] finding it expresses, unit)
    "lateral_spread [-]": ("x", "-"),
    "transport_speed [m/s]": ("y", "m/s"),
    "stratification [m]": ("z", "m"),
    "middle_accumulation [-]": ("rx", "-"),
    "side_concentration [-]": ("ry", "-"),
    "annularity [-]": ("rz", "-"),
}


# numeric columns of the efficiency table (RunMetrics.row) that runs can be compared by
SEPARATION_COLUMNS = ("product_recovery [-]", "product_recovery_at [-]", "T50 [s]", "T90 [s]", "fines_removal [-]",
                      "fines_passage_rate [1/s]", "product_purity [-]", "newton_efficiency [-]",
                      "hancock_efficiency [-]", "on_deck [kg]", "left [kg]", "t_end [s]")
COMPARABLE = SEPARATION_COLUMNS + tuple(MEASURES) + ("drift_speed [m/s]", "bed_mass [kg]")


def distribution_measures(b: pd.DataFrame, deck: Deck, product: str = PRODUCT, fines: str = FINES) -> dict[str, float]:
    """The six per-DOF measures (see :data:`MEASURES`) of bed rows ``b`` (pooled, mass-weighted);
    ``product`` and ``fines`` name the species whose heights stratification compares."""
    if b.empty:
        return {k: float("nan") for k in MEASURES} | {"drift_speed [m/s]": float("nan"), "bed_mass [kg]": 0.0}
    return {
        "lateral_spread [-]": lateral_spread(b, deck),
        "transport_speed [m/s]": transport_speed(b),
        "stratification [m]": stratification(b, product, fines),
        "middle_accumulation [-]": middle_accumulation(b, deck),
        "side_concentration [-]": side_concentration(b, deck),
        "annularity [-]": annularity(b, deck),
        "drift_speed [m/s]": drift_speed(b),
        "bed_mass [kg]": float(b["mass"].sum() / max(1, b["time"].nunique())),
    }


def window_times(run: RunData, window: tuple[float, float] | None = None, max_frames: int = 20) -> np.ndarray:
    """Output times in ``window`` [s] (default: the second half of the run), thinned evenly to
    at most ``max_frames`` (so a long run is not read whole)."""
    lo, hi = window if window is not None else (run.duration / 2, np.inf)
    t = run.frame_times[(run.frame_times >= lo) & (run.frame_times <= hi)]
    if len(t) > max_frames:
        t = t[np.unique(np.round(np.linspace(0, len(t) - 1, max_frames)).astype(int))]
    return t


def window_bed(run: RunData, window=None, max_frames: int = 20) -> pd.DataFrame:
    """Pooled bed rows of the frames of :func:`window_times`."""
    return bed(run.frames(window_times(run, window, max_frames)), run.deck)


def run_measures(run: RunData, window: tuple[float, float] | None = None, max_frames: int = 20) -> dict[str, float]:
    """Distribution measures of a run over the frames in ``window`` [s] (default: second half)."""
    return distribution_measures(window_bed(run, window, max_frames), run.deck)


# ----------------------------------------------------------------------------- velocity field
@dataclass(frozen=True)
class VelocityField:
    """Bed velocity on a grid over the deck at one instant ([TLIVS] Figs. 8-13).

    xi_edges (nx+1,), s_edges (ns+1,) [m]; v1 (ns, nx, 2) [m/s] mass-weighted mean in-plane
    velocity (components along e_x, e_s); v2 (ns, nx) [m/s] mean normal velocity v.e_n;
    mass (ns, nx) [kg]; count (ns, nx).  Empty cells hold NaN velocities.
    """

    time: float
    xi_edges: np.ndarray
    s_edges: np.ndarray
    v1: np.ndarray
    v2: np.ndarray
    mass: np.ndarray
    count: np.ndarray


def velocity_field(b: pd.DataFrame, deck: Deck, nx: int = 16, ns: int = 30, time: float = float("nan")) -> VelocityField:
    """Grid the bed rows ``b`` (one frame, or a few pooled) into nx x ns cells over the deck."""
    xe = np.linspace(-deck.width / 2, deck.width / 2, nx + 1)
    se = np.linspace(-deck.length / 2, deck.length / 2, ns + 1)
    ix = np.clip(np.searchsorted(xe, b["xi"].to_numpy(), side="right") - 1, 0, nx - 1)
    js = np.clip(np.searchsorted(se, b["s"].to_numpy(), side="right") - 1, 0, ns - 1)
    cell = js * nx + ix
    m = b["mass"].to_numpy()
    mass = np.bincount(cell, weights=m, minlength=nx * ns)
    count = np.bincount(cell, minlength=nx * ns)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = [np.bincount(cell, weights=m * b[c].to_numpy(), minlength=nx * ns) / mass for c in ("v_xi", "v_s", "v_n")]
    shape = (ns, nx)
    v1 = np.stack([mean[0].reshape(shape), mean[1].reshape(shape)], axis=-1)
    return VelocityField(float(time), xe, se, v1, mean[2].reshape(shape), mass.reshape(shape), count.reshape(shape))


def run_velocity_fields(run: RunData, times=None, nx: int = 16, ns: int = 30) -> list[VelocityField]:
    """Velocity fields at the output times nearest ``times`` (default 1/6, 1/2, 5/6 of the run)."""
    times = np.array([1 / 6, 1 / 2, 5 / 6]) * run.duration if times is None else np.asarray(times, float)
    out = []
    for t in nearest_frame_times(run, times):
        out.append(velocity_field(bed(run.frames([t]), run.deck), run.deck, nx, ns, t))
    return out


# ----------------------------------------------------------------------------- one run
@dataclass(frozen=True)
class RunMetrics:
    """Everything stage 3 computes for one run."""

    name: str
    dof: str
    accounting: Accounting
    separation: Separation
    measures: dict
    residence: pd.DataFrame
    passage: pd.DataFrame
    fields: list
    deck: Deck
    decks: pd.DataFrame         # deck_summary
    profile: pd.DataFrame       # passage_profile
    bed: pd.DataFrame           # pooled bed rows of the measuring window (for figures)
    drive: str = "stage 1"      # how the deck moved (run.json ``drive``): stage 1, imposed, still
    shared_with: str = ""       # run whose copy this is (run.json ``shared_with``; "" for a run of its own)
    seed: int | None = None     # feed seed (run.json ``seed``): runs of one seed share their charge
    roles: tuple = (PRODUCT, FINES)   # (product, fines) species names (run.json ``roles``)
    stop: str = ""              # why the run ended (run.json ``stop_reason``)
    eta_at: float | None = None  # [s] the time of the table's ``product_recovery_at`` column
    window: tuple | None = None  # (t1, t2) [s] of the bed measures and the passage rate (None: second half)
    product_settled: bool = False  # all the product of the feed plan was fed and has left the top deck
    check_s: float = 0.0        # [s] the run's accounting-check interval (run.json ``check_interval_s``)

    @property
    def curves(self) -> pd.DataFrame:
        """eta(t) and the fines' passage curve (:func:`curves`)."""
        return curves(self.accounting, *self.roles)

    def known_until(self, column: str = "product_recovery [-]") -> float:
        """Time [s] up to which ``column`` of :attr:`curves` is known: the run's end, or for ever
        (inf) where it can no longer change -- the top deck empty, the bed at rest on a still
        deck, and for eta also all the product of the feed plan fed and gone from the top deck."""
        final = self.stop in FINAL or (column == "product_recovery [-]" and self.product_settled)
        return math.inf if final else self.accounting.t_end

    def row(self) -> dict:
        """One row of the efficiency table."""
        s, acc = self.separation, self.accounting
        product, fines = self.roles
        row = {"run": self.name, "dof": self.dof, "drive": self.drive, "shared_with": self.shared_with,
               "seed": self.seed, "product": product, "fines": fines,
               "product_recovery [-]": s.recovery, "fines_removal [-]": s.fines_removal,
               "product_purity [-]": s.purity, "newton_efficiency [-]": s.newton,
               "hancock_efficiency [-]": s.hancock,
               "product_fed [kg]": s.product_fed, "product_overflow [kg]": s.product_overflow,
               "fines_fed [kg]": s.fines_fed, "fines_underflow [kg]": s.fines_underflow,
               "on_deck [kg]": acc.mass("on_deck"), "left [kg]": acc.mass("left"),
               "t_end [s]": acc.t_end, "stop": self.stop,
               "T50 [s]": time_to_fraction(acc, product, "discharged", 0.5),
               "T90 [s]": time_to_fraction(acc, product, "discharged", 0.9),
               "fines_passage_rate [1/s]": passage_hazard(acc, fines, self.window)}
        if self.eta_at is not None:   # known after the end only where no product was left to move
            # events are timed to a check: a run that ends within one check of eta_at has reached it
            ok = self.eta_at <= self.known_until() + self.check_s + 1e-12
            row["product_recovery_at [-]"] = (float(outcome_curve(acc, product, "discharged", [self.eta_at])[0])
                                              if ok else float("nan"))
        row.update(self.measures)
        return row


def analyse_run(folder: str | Path, name: str | None = None, window=None, bin_s: float | None = None,
                field_times=None, nx: int = 16, ns: int = 30, max_frames: int = 20,
                eta_at: float | None = None) -> RunMetrics:
    """Validate a run folder and compute its accounting, separation, measures and fields.

    ``eta_at`` [s]: also report eta at this time (``product_recovery_at [-]``; NaN for a run
    that ended more than one accounting check before it, except one whose eta could not change
    any more: its top deck empty,
    its bed at rest, or all of its product fed and gone from the top deck: its final eta).
    ``window`` (t1, t2) [s] of the bed measures: by default the measuring window after a
    steady state (run.json ``measure_from_s``), else the second half.
    """
    run = load_run(folder)
    acc = account(run)
    roles = run_roles(run.meta)
    if window is None and run.meta.get("measure_from_s") is not None:   # after a steady state
        window = (float(run.meta["measure_from_s"]), acc.t_end)
    bin_s = bin_s or max(acc.t_end / 20, 1e-9)
    b = window_bed(run, window, max_frames)
    return RunMetrics(name or Path(folder).name, run.dof, acc, separation(acc, *roles),
                      distribution_measures(b, run.deck, *roles),
                      residence_summary(acc), passage_rate(acc, bin_s), run_velocity_fields(run, field_times, nx, ns),
                      run.deck, deck_summary(run.info, run.events, acc.t_end), passage_profile(acc, run.deck), b,
                      str(run.meta.get("drive", "stage 1")), str(run.meta.get("shared_with") or ""),
                      run.meta.get("seed"), roles, str(run.meta.get("stop_reason") or ""), eta_at, window,
                      product_settled(run.info, acc, roles[0]), float(run.meta.get("check_interval_s") or 0.0))


def product_settled(info: pd.DataFrame, acc: Accounting, product: str) -> bool:
    """True when every ``product`` particle of the feed plan (``info``) was fed by the end of
    the accounting and none is still on the top deck: its eta(t) is final from then on."""
    planned = info[info["species"] == product]
    return bool(len(planned)) and bool((planned["feed_time"] <= acc.t_end + 1e-12).all()) \
        and acc.mass("on_deck", product) == 0.0


def run_roles(meta: dict) -> tuple[str, str]:
    """(product, fines) species of a run: run.json ``roles`` {product, fines}, by default
    (``"ginseng"``, ``"ccf"``), the [TLIVS] names (run folders written before roles existed)."""
    roles = meta.get("roles") or {}
    return str(roles.get("product", PRODUCT)), str(roles.get("fines", FINES))
