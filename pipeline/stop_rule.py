"""When a DEM run of a study may stop: as soon as the material has had its time on the deck.

A screen's efficiency is decided over the material's whole residence time, which is far
longer than the time a charge takes to land. A run therefore lasts until a stated share of the
product has left the top deck, or the deck is empty, or (continuous feed) the outflow has
matched the inflow for a while and a measuring window has followed; ``dem.duration`` is the
longest it may last. The rule is evaluated on the host at every output frame, from each
particle's feed time and the time it left the top deck (and, for the rest rule below, the
bed's largest displacement over the last output interval and the frame before it, which the
run's checkpoint keeps), so a resumed run stops exactly where the uninterrupted one does.

Study keys (``dem.until``; all optional, a rule applies when its keys are given)::

    until:
      product_fraction: 0.9     # stop once 90 % of the product mass to be fed has left the top deck
      window: 1.0               # [s] continuous feed: outflow vs inflow over this window ...
      tolerance: 0.05           # ... within 5 % for every species (steady state) ...
      measure_window: 2.0       # [s] ... then run this much longer and stop (default 0)

Independently of these keys a run stops when every particle of its feed plan has been fed and
has left the top deck ("the top deck is empty"), and a run on a still deck stops once every
particle has been fed and the bed is at rest: over each of the last two output intervals no
particle has moved farther than 1 mm/s times the interval. Static friction then holds every
particle where it is, so no measure can change any more (a bed that creeps or rolls keeps
running; a sphere that only spins or chatters in place does not).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.config import ConfigError, as_float, check_keys

TERMINAL = ("passed_deck", "discharged")   # on deck 0; ``left_domain`` on any deck is terminal too


@dataclass(frozen=True)
class StopRule:
    """A validated ``dem.until``: product_fraction [-] (None: not used), window [s] (None: no
    steady-state rule), tolerance [-], measure_window [s]."""

    product_fraction: float | None = None
    window: float | None = None
    tolerance: float = 0.05
    measure_window: float = 0.0


def parse_until(data, continuous: bool, key: str = "dem.until") -> StopRule:
    """``dem.until`` -> StopRule; ``continuous``: the feed has a rate (``feed.rate``)."""
    if data is None:
        return StopRule()
    if not isinstance(data, dict):
        raise ConfigError(key, "must be a mapping with product_fraction and/or window, tolerance, measure_window")
    check_keys(data, {"product_fraction", "window", "tolerance", "measure_window"}, key)
    frac = data.get("product_fraction")
    if frac is not None:
        frac = as_float(frac, f"{key}.product_fraction", positive=True)
        if frac > 1.0:
            raise ConfigError(f"{key}.product_fraction", f"must lie in (0, 1], got {frac:g}")
    steady = {k: data[k] for k in ("window", "tolerance", "measure_window") if data.get(k) is not None}
    if steady and not continuous:
        name = next(iter(steady))
        raise ConfigError(f"{key}.{name}", "the steady-state rule needs a continuous feed (feed.rate); "
                                           "a batch stops by product_fraction")
    window = None if "window" not in steady else as_float(steady["window"], f"{key}.window", positive=True)
    if steady and window is None:
        raise ConfigError(f"{key}.window", "missing: the steady-state rule needs its window [s]")
    tol = as_float(steady.get("tolerance", 0.05), f"{key}.tolerance", positive=True)
    measure = as_float(steady.get("measure_window", 0.0), f"{key}.measure_window", nonnegative=True)
    return StopRule(frac, window, tol, measure)


def left_times(n: int, event_rows, out: np.ndarray | None = None) -> np.ndarray:
    """(n,) time [s] each particle left the top deck (through it, over its discharge end or out
    of the domain), inf if it has not. ``event_rows``: the detector's (id, event, deck, time, ...);
    ``out``: the times so far, updated in place with these (newer) rows."""
    out = np.full(n, np.inf) if out is None else out
    for pid, event, deck, t, *_ in event_rows:
        if (event in TERMINAL and deck == 0) or event == "left_domain":
            out[pid] = min(out[pid], t)
    return out


def _steady(t: float, rule: StopRule, species, mass, feed_time, left_at) -> bool:
    """Outflow of the top deck matches the inflow within the tolerance over (t - window, t],
    for every species fed in that window."""
    t0 = t - rule.window
    if t0 < 0:
        return False
    fed = (feed_time > t0) & (feed_time <= t)
    out = (left_at > t0) & (left_at <= t)
    if not fed.any():
        return False
    for sp in np.unique(species[fed]):
        m_in = float(mass[fed & (species == sp)].sum())
        m_out = float(mass[out & (species == sp)].sum())
        if abs(m_out / m_in - 1.0) > rule.tolerance:
            return False
    return True


EMPTY = "the top deck is empty"   # stop reasons after which no measure can change ...
REST = "the bed is at rest on a still deck"
FINAL = (EMPTY, REST)
REST_SPEED = 1e-3   # [m/s] ... no particle moves faster than this between two output frames
REST_COLUMNS = ("id", "x", "y", "z")   # what the rule keeps of the last frame (and checkpoints)


def bed_motion(frame, before, interval: float) -> float:
    """Largest speed of the particles between two output frames [m/s]: |x - x_before| / interval.

    ``frame`` and ``before`` have columns id, x, y, z [m]; ``interval`` [s] lies between them.
    A particle of ``frame`` missing from ``before`` (just fed), or no ``before``, gives inf; an
    empty frame 0. The displacement, not the velocity, is what "at rest" means for the
    accounting, and it is blind to a sphere that chatters in place (a numerical period-2
    velocity reversal of a small sphere pinched under a heavy one at a coarse step, see
    `kernels.contact.slip_damping`), which would otherwise keep a still deck "moving" for ever.
    """
    if len(frame) == 0:
        return 0.0
    if before is None:
        return math.inf
    prev = before.set_index("id")[["x", "y", "z"]]
    now = frame.set_index("id")[["x", "y", "z"]]
    if not now.index.isin(prev.index).all():
        return math.inf
    step = now.to_numpy() - prev.loc[now.index].to_numpy()
    return float(np.max(np.linalg.norm(step, axis=1))) / interval


def at_rest(motion_now: float, motion_before: float) -> bool:
    """True when the `bed_motion` of two successive frame intervals lies below REST_SPEED."""
    return motion_now < REST_SPEED and motion_before < REST_SPEED


@dataclass(frozen=True)
class Stop:
    """Why a run stopped; ``measure_from`` [s]: start of the measuring window after a steady
    state (stage 3 measures the bed there), None for the other rules."""

    reason: str
    measure_from: float | None = None


def stop_reason(t: float, rule: StopRule, product: str, species, mass, feed_time, left_at,
                frame_times, resting: bool = False) -> Stop | None:
    """Why the run stops at output time ``t`` [s] (a :class:`Stop`), or None to go on.

    Parameters
    ----------
    species, mass [kg], feed_time [s], left_at [s] : (n,) per particle of the whole feed plan
        (``left_at`` from :func:`left_times`, inf while on the deck or not yet fed)
    frame_times : the output times so far, ascending, ending at ``t``. The steady state is
        tested at the newest of them that lies ``measure_window`` before ``t``: the rule is
        called at every output time, so each output time is tested once, and the run stops at
        the first output time ``measure_window`` after the first steady one (also after a
        resume: the earlier ones were tested before and were not steady).
    resting : the deck is still and the bed is `at_rest`
    """
    fed = feed_time <= t + 1e-12
    left = left_at <= t + 1e-12
    if fed.all() and left.all():
        return Stop(EMPTY)
    if fed.all() and resting:
        return Stop(REST)
    if rule.product_fraction is not None:
        is_p = species == product
        total = float(mass[is_p].sum())
        share = float(mass[is_p & left].sum()) / total if total > 0 else math.nan
        if share >= rule.product_fraction - 1e-12:
            return Stop(f"{100 * share:.1f} % of the {product} has left the top deck "
                        f"(until {100 * rule.product_fraction:g} %)")
    if rule.window is not None:
        frame_times = np.asarray(frame_times, float)
        due = frame_times[frame_times <= t - rule.measure_window + 1e-9]
        if len(due):
            ts = float(due[-1])
            if _steady(ts, rule, species, mass, feed_time, left_at):
                return Stop(f"steady state at t = {ts:.4g} s (outflow = inflow within {100 * rule.tolerance:g} % "
                            f"over {rule.window:g} s), then {t - ts:.4g} s of measuring", ts)
    return None
