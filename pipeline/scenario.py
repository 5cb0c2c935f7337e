"""DEM scenario YAML -> validated dataclasses (SI units).

The required keys work exactly as written::

    dem: {duration: 0.002, time_step: 1.0e-8, output_interval: 1.0e-6, gravity: [0, 0, 0]}
    materials: {alumina: {density: 4000, youngs_modulus: 3.8e11, poisson: 0.23}, ...}
    interactions: [{materials: [alumina, iron], restitution: 0.98, friction: 0.092,
                    rolling_friction: 0.0}]
    deck: {material: iron, length: 0.2, width: 0.2, inclination_deg: 0, apertures: null,
           motion: null}
    particles: [{material: alumina, radius: 0.0025, position: [0, 0, 0.0026],
                 velocity: [0, 0, -3.9], angular_velocity: [0, 0, 0]}]

Optional keys (documented defaults)
-----------------------------------
dem.rayleigh_fraction       instead of time_step: dt = fraction x Rayleigh step of the smallest sphere
dem.gravity                 default [0, 0, -9.81] m/s^2
dem.skin                    Verlet skin [m], default 0.1 x largest diameter
dem.clamp_normal_force      default false (LIGGGHTS default: attraction allowed at the end of a
                            damped contact; realised restitution = input e)
dem.rolling_model           standard (EDEM, default) | relative (LIGGGHTS cdt / EDEM RVD)
dem.min_steps_per_contact   default 10: refuse a dt that resolves a Hertz contact worse
dem.domain                  {min: [3], max: [3]} neighbour-grid box; spheres falling below
                            min z are frozen and leave the contact search. Default: deck and
                            particles plus margins.
dem.resort_every            re-sort spheres in cell order every N list builds (default 25, 0 off)
dem.neighbour_grid          auto (default: a second, fine grid for the small spheres when the
                            radii make the list build cheaper, kernels.neighbour) | single
interactions[k].surface_energy  JKR surface energy gamma [J/m^2] >= 0 (default 0: no cohesion),
                            EDEM "Hertz-Mindlin with JKR" between particles (not deck contacts);
                            see kernels.contact.jkr_hertz_mindlin
adhesion                    list of {materials: [a, b], surface_energy}: the same, given apart
                            (as in studies/materials/*.yaml); merged into the interaction of
                            that pair (`merge_adhesion`)
deck.thickness              plate thickness [m], default 0.002
deck.apertures              {diameter, pitch, pattern: square | staggered}
deck.side_walls             true: walls at x = +-width/2 (default false)
deck.end_walls              none | feed | discharge | both (default none), perpendicular to the plate
deck.bent                   {feed_length, discharge_length}: [TLIVS]'s bent plate, a horizontal
                            feed section before and a horizontal discharge section after the
                            inclined plate (apertures only in the inclined section)
deck.stack                  list of {offset: [3], apertures: ...}: further flat decks, the same
                            plate shifted by offset [m] (multi-deck screens)
deck.periodic_width         true: the deck is periodic across its width, x in [-width/2, width/2)
                            (a strip of a wider deck): contacts act through the boundary, a
                            particle leaving at one side re-enters at the other. Refused with
                            side_walls, with an aperture pitch that does not divide the width a
                            whole number of times, and with ry or rz motion (default false)
deck.motion.centre          rotation centre of the deck motion [m] (default [0, 0, 0])
deck.motion.start, .ramp    the deck is still until start [s], then its motion grows to full
                            amplitude over ramp [s] (pipeline.motion.DeckMotion; default 0, 0)
particles[k] generator      {generate: random_box, count, material, radius (or [r_min, r_max]),
                            box_min: [3], box_max: [3], seed, velocity}: random non-overlapping
                            spheres drawn with numpy default_rng(seed)
dem.local_damping           Cundall local damping alpha in [0, 1) on fibre spheres (default 0:
                            off; for quasi-static settling only, kernels/bond.py local_damping)

Bodies: clumps and fibres (templates)
-------------------------------------
templates                   mapping NAME -> template, one of
    {kind: sphere, radius, material}
    {kind: clump, spheres: [{position: [3], radius}, ...], material}   rigid, members may overlap
    {kind: root, length, head_radius, tip_radius, material, n_spheres?}  tapered tap root
                            (pipeline.templates.tapered_root, along +x from x = 0)
    {kind: fibre, length, diameter, segments, material, youngs_modulus?, bond_damping?,
     strength?}             ``segments`` spheres of diameter d along +x joined by beam bonds
                            (E defaults to the material's; G = E / (2 (1 + nu)); bond_damping
                            = damping ratio zeta, default 0.1; strength [Pa] = tensile and shear
                            strength, or {tensile, shear}; default unbreakable)
    A clump's mass and inertia are those of the union of its spheres at the material's density.
particles[k] body           {template: NAME, position: [3], orientation, velocity: [3],
                            angular_velocity: [3], clamped_links: [k, ...]}: one body whose centre
                            of mass is at ``position``; ``orientation`` rotates the template frame:
                            a quaternion [w, x, y, z] or {euler_deg: [a, b, c]} (extrinsic
                            rotations about world x, then y, then z; default none).
                            ``clamped_links`` (fibres only): spheres held fixed, neither moved nor
                            rotated (a cantilever's clamp).
particles[k] generator      {generate: random_bodies, template: NAME, count, box_min: [3],
                            box_max: [3], seed, velocity, orientation: random | fixed}: bodies
                            placed without overlap of their bounding spheres (random sequential
                            addition, numpy default_rng(seed)); random orientations are uniform.
Output ids: free spheres first (scenario order, as before), then bodies in scenario order; one
row per body: a clump's centre of mass (V, omega of the body), a fibre's centre of mass (mass-
weighted mean velocity and angular velocity of its spheres).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.config import (ConfigError, as_float, as_vector, check_keys, load_yaml,
                             parse_yaml, require)
from pipeline.motion import DeckMotion

ROLLING_MODELS = ("standard", "relative")
PATTERNS = ("square", "staggered")
END_WALLS = ("none", "feed", "discharge", "both")


@dataclass(frozen=True)
class DemSettings:
    duration: float                 # [s]
    output_interval: float          # [s]
    time_step: float | None         # [s] absolute, or None
    rayleigh_fraction: float | None  # [-] of the Rayleigh step, or None
    gravity: np.ndarray             # (3,) [m/s^2]
    skin: float | None              # [m]
    clamp_normal_force: bool
    rolling_model: str
    min_steps_per_contact: float
    domain_min: np.ndarray | None   # (3,) [m]
    domain_max: np.ndarray | None   # (3,) [m]
    resort_every: int
    local_damping: float = 0.0      # [-] Cundall alpha on fibre spheres (0 = off)
    neighbour_grid: str = "auto"    # auto | single (kernels.neighbour.two_level_split)


@dataclass(frozen=True)
class Material:
    name: str
    density: float          # [kg/m^3]
    youngs_modulus: float   # [Pa]
    poisson: float          # [-]

    @property
    def shear_modulus(self):
        """G = E / (2 (1 + nu)) [Pa]."""
        return self.youngs_modulus / (2.0 * (1.0 + self.poisson))


@dataclass(frozen=True)
class Interaction:
    materials: tuple[str, str]
    restitution: float      # [-]
    friction: float         # [-] static
    rolling_friction: float  # [-]
    surface_energy: float = 0.0  # [J/m^2] JKR cohesion (0 = none; particle pairs only)


@dataclass(frozen=True)
class Apertures:
    diameter: float  # [m]
    pitch: float     # [m] centre distance of neighbouring holes
    pattern: str     # square | staggered


@dataclass(frozen=True)
class StackedDeck:
    offset: np.ndarray          # (3,) [m]
    apertures: Apertures | None


@dataclass(frozen=True)
class Deck:
    material: str
    length: float               # [m] along the plate (y)
    width: float                # [m] across (x)
    inclination_deg: float      # [deg] about x, descending towards +y
    thickness: float            # [m]
    apertures: Apertures | None
    motion: DeckMotion | None
    side_walls: bool
    end_walls: str
    feed_length: float          # [m] bent plate: horizontal feed section (0 = none)
    discharge_length: float     # [m] bent plate: horizontal discharge section (0 = none)
    stack: tuple[StackedDeck, ...] = ()
    periodic_width: bool = False  # x periodic over [-width/2, width/2) (no side walls)

    @property
    def inclination_rad(self):
        return math.radians(self.inclination_deg)


@dataclass(frozen=True)
class Particles:
    """Explicit spheres, all arrays of length n."""
    material: tuple[str, ...]
    radius: np.ndarray             # (n,) [m]
    position: np.ndarray           # (n, 3) [m]
    velocity: np.ndarray           # (n, 3) [m/s]
    angular_velocity: np.ndarray   # (n, 3) [rad/s]
    species: tuple[str, ...] | None = None  # template name or material name per sphere

    def __len__(self):
        return len(self.radius)


@dataclass(frozen=True)
class Scenario:
    dem: DemSettings
    materials: dict[str, Material]
    interactions: dict[frozenset, Interaction]
    deck: Deck | None
    particles: Particles
    source: str = "scenario"
    text: str = ""
    templates: dict = field(default_factory=dict)   # name -> BodyTemplate
    bodies: tuple = ()                              # BodyPlacement, in id order after spheres

    def interaction(self, a, b):
        """The interaction of materials a and b (order-free), or ConfigError."""
        key = frozenset((a, b))
        if key not in self.interactions:
            raise ConfigError("interactions", f"no entry for materials [{a}, {b}]")
        return self.interactions[key]


# ------------------------------------------------------------------------------- parsers
def _bool(value, key):
    if not isinstance(value, bool):
        raise ConfigError(key, f"must be true or false, got {value!r}")
    return value


NEIGHBOUR_GRIDS = ("auto", "single")


def parse_dem(data) -> DemSettings:
    where = "dem"
    if not isinstance(data, dict):
        raise ConfigError(where, "must be a mapping")
    check_keys(data, {"duration", "time_step", "rayleigh_fraction", "output_interval", "gravity",
                      "skin", "clamp_normal_force", "rolling_model", "min_steps_per_contact",
                      "domain", "resort_every", "local_damping", "neighbour_grid"}, where)
    duration = as_float(require(data, "duration", where), "dem.duration", positive=True)
    out = as_float(require(data, "output_interval", where), "dem.output_interval", positive=True)
    has_dt = data.get("time_step") is not None
    has_rf = data.get("rayleigh_fraction") is not None
    if has_dt == has_rf:
        raise ConfigError("dem.time_step", "give exactly one of time_step or rayleigh_fraction")
    dt = as_float(data["time_step"], "dem.time_step", positive=True) if has_dt else None
    rf = None
    if has_rf:
        rf = as_float(data["rayleigh_fraction"], "dem.rayleigh_fraction", positive=True)
        if rf > 1.0:
            raise ConfigError("dem.rayleigh_fraction", f"must be <= 1, got {rf:g}")
    gravity = as_vector(data.get("gravity", [0.0, 0.0, -9.81]), "dem.gravity")
    skin = data.get("skin")
    skin = None if skin is None else as_float(skin, "dem.skin", positive=True)
    clamp = _bool(data.get("clamp_normal_force", False), "dem.clamp_normal_force")
    rolling = data.get("rolling_model", "standard")
    if rolling not in ROLLING_MODELS:
        raise ConfigError("dem.rolling_model", f"unknown model {rolling!r}; use one of "
                          f"{', '.join(ROLLING_MODELS)}")
    msc = as_float(data.get("min_steps_per_contact", 10), "dem.min_steps_per_contact",
                   positive=True)
    dmin = dmax = None
    if data.get("domain") is not None:
        dom = data["domain"]
        if not isinstance(dom, dict):
            raise ConfigError("dem.domain", "must be a mapping with min and max")
        check_keys(dom, {"min", "max"}, "dem.domain")
        dmin = as_vector(require(dom, "min", "dem.domain"), "dem.domain.min")
        dmax = as_vector(require(dom, "max", "dem.domain"), "dem.domain.max")
        if np.any(dmax <= dmin):
            raise ConfigError("dem.domain", "max must exceed min in x, y and z")
    resort = data.get("resort_every", 25)
    if isinstance(resort, bool) or not isinstance(resort, int) or resort < 0:
        raise ConfigError("dem.resort_every", f"must be a non-negative integer, got {resort!r}")
    alpha = as_float(data.get("local_damping", 0.0), "dem.local_damping", nonnegative=True)
    if alpha >= 1.0:
        raise ConfigError("dem.local_damping", f"must lie in [0, 1), got {alpha:g}")
    grid = data.get("neighbour_grid", "auto")
    if grid not in NEIGHBOUR_GRIDS:
        raise ConfigError("dem.neighbour_grid", f"unknown grid {grid!r}; use one of "
                          f"{', '.join(NEIGHBOUR_GRIDS)}")
    return DemSettings(duration, out, dt, rf, gravity, skin, clamp, rolling, msc, dmin, dmax,
                       resort, alpha, grid)


def parse_materials(data) -> dict[str, Material]:
    if not isinstance(data, dict) or not data:
        raise ConfigError("materials", "must be a non-empty mapping of name -> properties")
    out = {}
    for name, props in data.items():
        key = f"materials.{name}"
        if not isinstance(props, dict):
            raise ConfigError(key, "must be a mapping with density, youngs_modulus, poisson")
        check_keys(props, {"density", "youngs_modulus", "poisson"}, key)
        rho = as_float(require(props, "density", key), f"{key}.density", positive=True)
        E = as_float(require(props, "youngs_modulus", key), f"{key}.youngs_modulus",
                     positive=True)
        nu = as_float(require(props, "poisson", key), f"{key}.poisson")
        if not -1.0 < nu < 0.5:
            raise ConfigError(f"{key}.poisson", f"must lie in (-1, 0.5), got {nu:g}")
        out[str(name)] = Material(str(name), rho, E, nu)
    return out


def _material_name(value, key, materials):
    if value not in materials:
        raise ConfigError(key, f"unknown material {value!r}; defined: {', '.join(materials)}")
    return value


def parse_interactions(data, materials) -> dict[frozenset, Interaction]:
    if not isinstance(data, list):
        raise ConfigError("interactions", "must be a list of {materials: [a, b], restitution, "
                          "friction, rolling_friction}")
    out = {}
    for i, item in enumerate(data):
        key = f"interactions[{i}]"
        if not isinstance(item, dict):
            raise ConfigError(key, "must be a mapping")
        check_keys(item, {"materials", "restitution", "friction", "rolling_friction",
                          "surface_energy"}, key)
        pair = require(item, "materials", key)
        if not isinstance(pair, (list, tuple)) or len(pair) != 2:
            raise ConfigError(f"{key}.materials", "must be a list of two material names")
        a = _material_name(pair[0], f"{key}.materials[0]", materials)
        b = _material_name(pair[1], f"{key}.materials[1]", materials)
        e = as_float(require(item, "restitution", key), f"{key}.restitution", positive=True)
        if e > 1.0:
            raise ConfigError(f"{key}.restitution", f"must lie in (0, 1], got {e:g}")
        mu = as_float(require(item, "friction", key), f"{key}.friction", nonnegative=True)
        mur = as_float(item.get("rolling_friction", 0.0), f"{key}.rolling_friction",
                       nonnegative=True)
        gamma = as_float(item.get("surface_energy", 0.0), f"{key}.surface_energy",
                         nonnegative=True)
        k = frozenset((a, b))
        if k in out:
            raise ConfigError(f"{key}.materials", f"pair [{a}, {b}] given twice")
        out[k] = Interaction((a, b), e, mu, mur, gamma)
    return out


def merge_adhesion(interactions, adhesion, key="adhesion"):
    """Copy of the ``interactions`` list with the ``adhesion`` list's surface energies merged in.

    ``adhesion`` is None or a list of ``{materials: [a, b], surface_energy}`` (J/m^2, >= 0), as in
    ``studies/materials/ginseng_ccf.yaml``; each pair must have an ``interactions`` entry that
    does not give ``surface_energy`` itself. Names are checked later by `parse_interactions`.
    """
    if adhesion is None:
        return interactions
    if not isinstance(adhesion, list):
        raise ConfigError(key, "must be a list of {materials: [a, b], surface_energy}")
    if not isinstance(interactions, list):
        return interactions  # parse_interactions reports it
    out = [dict(it) if isinstance(it, dict) else it for it in interactions]
    index = {}
    for k, it in enumerate(out):
        pair = it.get("materials") if isinstance(it, dict) else None
        if isinstance(pair, (list, tuple)) and len(pair) == 2:
            index.setdefault(frozenset(map(str, pair)), k)
    for i, item in enumerate(adhesion):
        ik = f"{key}[{i}]"
        if not isinstance(item, dict):
            raise ConfigError(ik, "must be a mapping")
        check_keys(item, {"materials", "surface_energy"}, ik)
        pair = require(item, "materials", ik)
        if not isinstance(pair, (list, tuple)) or len(pair) != 2:
            raise ConfigError(f"{ik}.materials", "must be a list of two material names")
        gamma = as_float(require(item, "surface_energy", ik), f"{ik}.surface_energy",
                         nonnegative=True)
        k = index.get(frozenset(map(str, pair)))
        if k is None:
            raise ConfigError(f"{ik}.materials",
                              f"no interactions entry for [{pair[0]}, {pair[1]}]")
        if "surface_energy" in out[k]:
            raise ConfigError(f"{ik}.materials", f"surface_energy of [{pair[0]}, {pair[1]}] is "
                              f"already given in interactions[{k}]")
        out[k]["surface_energy"] = gamma
    return out


def parse_apertures(data, key) -> Apertures | None:
    if data is None:
        return None
    if not isinstance(data, dict):
        raise ConfigError(key, "must be null or {diameter, pitch, pattern}")
    check_keys(data, {"diameter", "pitch", "pattern"}, key)
    d = as_float(require(data, "diameter", key), f"{key}.diameter", positive=True)
    p = as_float(require(data, "pitch", key), f"{key}.pitch", positive=True)
    pattern = data.get("pattern", "square")
    if pattern not in PATTERNS:
        raise ConfigError(f"{key}.pattern", f"unknown pattern {pattern!r}; use square or staggered")
    if d >= p:
        raise ConfigError(f"{key}.diameter", f"aperture {d:g} m is not narrower than its pitch "
                          f"{p:g} m (holes would merge)")
    return Apertures(d, p, pattern)


def parse_deck(data) -> Deck | None:
    if data is None:
        return None
    where = "deck"
    if not isinstance(data, dict):
        raise ConfigError(where, "must be a mapping")
    check_keys(data, {"material", "length", "width", "inclination_deg", "thickness", "apertures",
                      "motion", "side_walls", "end_walls", "bent", "stack", "periodic_width"}, where)
    mat = require(data, "material", where)
    length = as_float(require(data, "length", where), "deck.length", positive=True)
    width = as_float(require(data, "width", where), "deck.width", positive=True)
    incl = as_float(data.get("inclination_deg", 0.0), "deck.inclination_deg")
    if not -80.0 <= incl <= 80.0:
        raise ConfigError("deck.inclination_deg", f"must lie in [-80, 80], got {incl:g}")
    thick = as_float(data.get("thickness", 0.002), "deck.thickness", positive=True)
    aps = parse_apertures(data.get("apertures"), "deck.apertures")
    motion = None
    if data.get("motion") is not None:
        m = data["motion"]
        if not isinstance(m, dict):
            raise ConfigError("deck.motion", "must be null or {harmonics: [...], centre: [3]}")
        check_keys(m, {"harmonics", "centre", "start", "ramp"}, "deck.motion")
        centre = as_vector(m.get("centre", [0.0, 0.0, 0.0]), "deck.motion.centre")
        harm = m.get("harmonics")
        if not isinstance(harm, list):
            raise ConfigError("deck.motion.harmonics", "must be a list of {dof, amplitude, "
                              "frequency_hz, phase_rad}")
        motion = DeckMotion.from_harmonics(harm, centre=centre, where="deck.motion.harmonics")
        start = as_float(m.get("start", 0.0), "deck.motion.start", nonnegative=True)
        ramp = as_float(m.get("ramp", 0.0), "deck.motion.ramp", nonnegative=True)
        try:
            motion = motion.starting(start, ramp)
        except ValueError as err:
            raise ConfigError("deck.motion.ramp", str(err)) from None
    side = _bool(data.get("side_walls", False), "deck.side_walls")
    ends = data.get("end_walls", "none")
    if ends is None or ends is False:
        ends = "none"
    if ends is True:
        ends = "both"
    if ends not in END_WALLS:
        raise ConfigError("deck.end_walls", f"must be one of {', '.join(END_WALLS)}, got {ends!r}")
    feed = discharge = 0.0
    if data.get("bent") is not None:
        b = data["bent"]
        if not isinstance(b, dict):
            raise ConfigError("deck.bent", "must be {feed_length, discharge_length}")
        check_keys(b, {"feed_length", "discharge_length"}, "deck.bent")
        feed = as_float(b.get("feed_length", 0.0), "deck.bent.feed_length", nonnegative=True)
        discharge = as_float(b.get("discharge_length", 0.0), "deck.bent.discharge_length",
                             nonnegative=True)
    stack = []
    for i, item in enumerate(data.get("stack") or []):
        key = f"deck.stack[{i}]"
        if not isinstance(item, dict):
            raise ConfigError(key, "must be {offset: [3], apertures: ...}")
        check_keys(item, {"offset", "apertures"}, key)
        stack.append(StackedDeck(as_vector(require(item, "offset", key), f"{key}.offset"),
                                 parse_apertures(item.get("apertures"), f"{key}.apertures")))
    periodic = _bool(data.get("periodic_width", False), "deck.periodic_width")
    if periodic:
        if side:
            raise ConfigError("deck.side_walls", "a periodic width (deck.periodic_width: true) has "
                              "no side walls: remove side_walls")
        check_periodic_apertures(width, aps, "deck.apertures")
        for i, st in enumerate(stack):
            check_periodic_apertures(width, st.apertures, f"deck.stack[{i}].apertures")
        motion = periodic_motion(motion, "deck.motion.harmonics")
    return Deck(mat, length, width, incl, thick, aps, motion, side, ends, feed, discharge,
                tuple(stack), periodic)


#: DOFs whose motion makes the deck's height or in-plane velocity vary across x
PERIODIC_BREAKING = ("ry", "rz")


def check_periodic_apertures(width, aps, key):
    """ConfigError unless the aperture lattice repeats across ``width`` [m] a whole number of
    times (its period across the deck is the pitch, square and staggered alike)."""
    if aps is None:
        return
    k = width / aps.pitch
    if abs(k - round(k)) > 1e-9 * k or round(k) < 1:
        raise ConfigError(f"{key}.pitch", f"{aps.pitch:g} m does not fit the periodic deck.width "
                          f"{width:g} m a whole number of times ({k:.6g}): use a width of n x pitch")


def periodic_motion(motion, key):
    """The deck motion a periodic width runs with, or ConfigError naming the DOF that breaks it.

    ry and rz would make the deck's height or in-plane velocity vary across x: an active ry or
    rz harmonic is refused, unless its amplitude is a numerical zero (<= 1e-9 of the motion's
    largest rotation amplitude, as stage 1 leaves a DOF still; `pipeline.study.drive_label`),
    which is frozen. x, y, z and rx keep every x alike. ``key`` names the motion in the message
    (``...harmonics`` gets the harmonic's index)."""
    if motion is None:
        return None
    from dataclasses import replace

    from pipeline import DOF_NAMES

    active = np.array(motion.active, bool)
    amp = np.asarray(motion.amplitude, float) * active
    if not amp.size:
        return motion
    rot = amp[:, 3:].max()
    for dof in PERIODIC_BREAKING:
        j = DOF_NAMES.index(dof)
        if active[j] and amp[:, j].max() <= 1e-9 * rot:
            active[j] = False
    for dof in PERIODIC_BREAKING:
        j = DOF_NAMES.index(dof)
        rows = np.flatnonzero(amp[:, j] > 0.0) if active[j] else []
        if len(rows):
            raise ConfigError(f"{key}[{int(rows[0])}]" if key.endswith("harmonics") else key,
                              f"DOF {dof} (amplitude {amp[rows[0], j]:.3g} rad) "
                              f"breaks the periodic width: the deck's "
                              f"{'height' if dof == 'ry' else 'in-plane velocity'} would vary "
                              f"across x; a periodic deck allows x, y, z and rx only")
    return motion if np.array_equal(active, motion.active) else replace(motion, active=active)


def _radius_spec(value, key):
    if isinstance(value, (list, tuple)):
        if len(value) != 2:
            raise ConfigError(key, "must be a number or [r_min, r_max]")
        lo = as_float(value[0], f"{key}[0]", positive=True)
        hi = as_float(value[1], f"{key}[1]", positive=True)
        if hi < lo:
            raise ConfigError(key, "r_max must not be smaller than r_min")
        return lo, hi
    r = as_float(value, key, positive=True)
    return r, r


def random_box(count, r_min, r_max, box_min, box_max, seed, key="particles",
               existing_pos=None, existing_r=None, max_tries=200):
    """Random non-overlapping spheres in a box (random sequential addition on the host).

    Parameters
    ----------
    count : int
        Number of spheres.
    r_min, r_max : float
        Radii are drawn uniformly in [r_min, r_max] [m].
    box_min, box_max : (3,) float
        The box the whole spheres lie in [m].
    seed : int
        Seed of ``numpy.random.default_rng``.
    existing_pos, existing_r : arrays or None
        Spheres already placed that the new ones must not overlap.
    max_tries : int
        Attempts per sphere before giving up with a ConfigError (box too full: random
        sequential addition jams near a solid fraction of ~0.38).

    Returns
    -------
    (pos (count, 3), radius (count,)) : numpy arrays [m]
    """
    rng = np.random.default_rng(seed)
    lo = np.asarray(box_min, float)
    hi = np.asarray(box_max, float)
    radii = rng.uniform(r_min, r_max, count) if r_max > r_min else np.full(count, r_min)
    cell = 2.0 * r_max
    grid: dict[tuple, list[int]] = {}
    all_pos = [] if existing_pos is None else [np.asarray(p, float) for p in existing_pos]
    all_r = [] if existing_r is None else [float(r) for r in existing_r]
    r_big = max([r_max] + all_r) if all_r else r_max
    reach = int(math.ceil((r_big + r_max) / cell))
    for k, (p, r) in enumerate(zip(all_pos, all_r)):
        grid.setdefault(tuple(np.floor(p / cell).astype(int)), []).append(k)
    out = np.empty((count, 3))
    for i in range(count):
        r = radii[i]
        if np.any(hi - lo < 2 * r):
            raise ConfigError(key, f"box {lo.tolist()}..{hi.tolist()} is thinner than a sphere")
        for _ in range(max_tries):
            p = rng.uniform(lo + r, hi - r)
            c = np.floor(p / cell).astype(int)
            ok = True
            for dx in range(-reach, reach + 1):
                for dy in range(-reach, reach + 1):
                    for dz in range(-reach, reach + 1):
                        for k in grid.get((c[0] + dx, c[1] + dy, c[2] + dz), ()):
                            if np.sum((all_pos[k] - p) ** 2) < (all_r[k] + r) ** 2:
                                ok = False
                                break
                        if not ok:
                            break
                    if not ok:
                        break
                if not ok:
                    break
            if ok:
                break
        else:
            raise ConfigError(key, f"could not place sphere {i + 1} of {count} without overlap: "
                              "the box is too full (use a larger box or fewer spheres)")
        grid.setdefault(tuple(c), []).append(len(all_pos))
        all_pos.append(p)
        all_r.append(r)
        out[i] = p
    return out, radii


TEMPLATE_KINDS = ("sphere", "clump", "root", "fibre")


@dataclass(frozen=True)
class BodyTemplate:
    """A named particle species (``templates:`` entry).

    ``shape`` is a `pipeline.templates.ClumpTemplate` (clump, root), a
    `pipeline.templates.FibreTemplate` (fibre) or None (sphere, of ``radius``).
    """
    name: str
    kind: str                 # sphere | clump | root | fibre
    material: str
    shape: object = None
    radius: float = 0.0       # [m] kind sphere
    youngs_modulus: float = 0.0   # [Pa] fibre bonds
    shear_modulus: float = 0.0    # [Pa] fibre bonds
    bond_damping: float = 0.0     # [-] fibre bond damping ratio
    tensile_strength: float = 0.0  # [Pa] fibre bonds, <= 0 unbreakable
    shear_strength: float = 0.0    # [Pa]

    @property
    def mass(self):
        """Mass of one body [kg]."""
        if self.kind == "sphere":
            return None
        if self.kind == "fibre":
            return float(self.shape.masses.sum())
        return float(self.shape.mass_properties.mass)

    def local_spheres(self):
        """(centres (k, 3) relative to the centre of mass in the template frame [m], radii (k,))."""
        if self.kind == "sphere":
            return np.zeros((1, 3)), np.array([self.radius])
        c = self.shape.centres
        if self.kind == "fibre":
            com = c.mean(axis=0)  # uniform segment masses
            return c - com, np.full(len(c), self.shape.radius)
        return c - self.shape.mass_properties.centre, self.shape.radii

    @property
    def bounding_radius(self):
        """Radius of the smallest sphere about the centre of mass enclosing all members [m]."""
        c, r = self.local_spheres()
        return float(np.max(np.linalg.norm(c, axis=1) + r))


@dataclass(frozen=True)
class BodyPlacement:
    """One clump or fibre of the scenario (``particles:`` entry with ``template:``)."""
    template: str
    position: np.ndarray          # (3,) centre of mass [m]
    quaternion: np.ndarray        # (4,) (w, x, y, z), template frame -> world
    velocity: np.ndarray          # (3,) [m/s]
    angular_velocity: np.ndarray  # (3,) [rad/s]
    clamped_links: tuple = ()     # fibre sphere indices held fixed


def _strength(value, key):
    if value is None:
        return 0.0, 0.0
    if isinstance(value, dict):
        check_keys(value, {"tensile", "shear"}, key)
        return (as_float(require(value, "tensile", key), f"{key}.tensile", positive=True),
                as_float(require(value, "shear", key), f"{key}.shear", positive=True))
    v = as_float(value, key, positive=True)
    return v, v


def parse_templates(data, materials) -> dict:
    """``templates:`` -> {name: BodyTemplate} (see the module docstring)."""
    from pipeline.templates import ClumpTemplate, fibre, tapered_root

    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError("templates", "must be a mapping of name -> template")
    out = {}
    for name, item in data.items():
        key = f"templates.{name}"
        if not isinstance(item, dict):
            raise ConfigError(key, "must be a mapping with kind and material")
        kind = require(item, "kind", key)
        if kind not in TEMPLATE_KINDS:
            raise ConfigError(f"{key}.kind", f"unknown kind {kind!r}; use one of "
                              f"{', '.join(TEMPLATE_KINDS)}")
        m = _material_name(require(item, "material", key), f"{key}.material", materials)
        mat = materials[m]
        if kind == "sphere":
            check_keys(item, {"kind", "material", "radius"}, key)
            r = as_float(require(item, "radius", key), f"{key}.radius", positive=True)
            out[name] = BodyTemplate(name, kind, m, None, radius=r)
        elif kind == "clump":
            check_keys(item, {"kind", "material", "spheres"}, key)
            sph = require(item, "spheres", key)
            if not isinstance(sph, list) or not sph:
                raise ConfigError(f"{key}.spheres", "must be a non-empty list of {position, radius}")
            cen, rad = [], []
            for k, sp in enumerate(sph):
                sk = f"{key}.spheres[{k}]"
                if not isinstance(sp, dict):
                    raise ConfigError(sk, "must be {position: [3], radius}")
                check_keys(sp, {"position", "radius"}, sk)
                cen.append(as_vector(require(sp, "position", sk), f"{sk}.position"))
                rad.append(as_float(require(sp, "radius", sk), f"{sk}.radius", positive=True))
            shape = ClumpTemplate(np.array(cen), np.array(rad), mat.density, name=name, key=key)
            out[name] = BodyTemplate(name, kind, m, shape)
        elif kind == "root":
            check_keys(item, {"kind", "material", "length", "head_radius", "tip_radius",
                              "n_spheres"}, key)
            ns = item.get("n_spheres")
            if ns is not None and (isinstance(ns, bool) or not isinstance(ns, int)):
                raise ConfigError(f"{key}.n_spheres", f"must be an integer, got {ns!r}")
            shape = tapered_root(require(item, "length", key), require(item, "head_radius", key),
                                 require(item, "tip_radius", key), mat.density, n_spheres=ns,
                                 name=name, key=key)
            out[name] = BodyTemplate(name, kind, m, shape)
        else:
            check_keys(item, {"kind", "material", "length", "diameter", "segments",
                              "youngs_modulus", "bond_damping", "strength"}, key)
            seg = require(item, "segments", key)
            if isinstance(seg, bool) or not isinstance(seg, int) or seg < 2:
                raise ConfigError(f"{key}.segments", f"must be an integer >= 2, got {seg!r}")
            shape = fibre(as_float(require(item, "length", key), f"{key}.length", positive=True),
                          as_float(require(item, "diameter", key), f"{key}.diameter",
                                   positive=True), seg, mat.density, key=key)
            E = as_float(item.get("youngs_modulus", mat.youngs_modulus), f"{key}.youngs_modulus",
                         positive=True)
            zeta = as_float(item.get("bond_damping", 0.1), f"{key}.bond_damping",
                            nonnegative=True)
            sig, tau = _strength(item.get("strength"), f"{key}.strength")
            out[name] = BodyTemplate(name, kind, m, shape, youngs_modulus=E,
                                     shear_modulus=E / (2.0 * (1.0 + mat.poisson)),
                                     bond_damping=zeta, tensile_strength=sig, shear_strength=tau)
    return out


def orientation_quaternion(value, key):
    """``orientation`` -> unit quaternion (w, x, y, z) (template frame -> world)."""
    if value is None:
        return np.array([1.0, 0.0, 0.0, 0.0])
    if isinstance(value, dict):
        check_keys(value, {"euler_deg", "quaternion"}, key)
        if len(value) != 1:
            raise ConfigError(key, "give exactly one of euler_deg or quaternion")
        if "euler_deg" in value:
            from scipy.spatial.transform import Rotation
            ang = as_vector(value["euler_deg"], f"{key}.euler_deg")
            x, y, z, w = Rotation.from_euler("xyz", ang, degrees=True).as_quat()
            return np.array([w, x, y, z])
        value = value["quaternion"]
    q = as_vector(value, key, length=4)
    nq = np.linalg.norm(q)
    if nq < 1e-12:
        raise ConfigError(key, "quaternion must not be zero")
    return q / nq


def random_quaternions(rng, count):
    """Uniformly distributed unit quaternions (normalised 4-D Gaussians), (count, 4)."""
    q = rng.normal(size=(count, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _count_value(item, key):
    count = require(item, "count", key)
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ConfigError(f"{key}.count", f"must be a positive integer, got {count!r}")
    return count


def _box(item, key):
    bmin = as_vector(require(item, "box_min", key), f"{key}.box_min")
    bmax = as_vector(require(item, "box_max", key), f"{key}.box_max")
    if np.any(bmax <= bmin):
        raise ConfigError(f"{key}.box_max", "must exceed box_min in x, y and z")
    return bmin, bmax


def _seed(item, key):
    seed = item.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ConfigError(f"{key}.seed", f"must be an integer, got {seed!r}")
    return seed


def parse_particles(data, materials, templates=None):
    """``particles:`` -> Particles (free spheres) when ``templates`` is None, else the pair
    (Particles, tuple of BodyPlacement). Free spheres, bodies and generated items never overlap
    (bodies by their bounding spheres)."""
    templates_given = templates is not None
    templates = templates or {}
    if not isinstance(data, list) or (not data and not templates):
        raise ConfigError("particles", "must be a non-empty list of spheres or generators")
    mats, rad, pos, vel, omg, species = [], [], [], [], [], []
    bodies = []
    occ_pos, occ_r = [], []  # everything placed so far (spheres, bounding spheres of bodies)

    def template_of(item, key):
        name = require(item, "template", key)
        if name not in templates:
            raise ConfigError(f"{key}.template", f"unknown template {name!r}; defined: "
                              f"{', '.join(templates) or 'none'}")
        return templates[name]

    def add_sphere(m, r, p, v, w, sp):
        mats.append(m)
        rad.append(r)
        pos.append(p)
        vel.append(v)
        omg.append(w)
        species.append(sp)
        occ_pos.append(p)
        occ_r.append(r)

    for i, item in enumerate(data):
        key = f"particles[{i}]"
        if not isinstance(item, dict):
            raise ConfigError(key, "must be a mapping")
        if item.get("generate") == "random_bodies":
            check_keys(item, {"generate", "template", "count", "box_min", "box_max", "seed",
                              "velocity", "orientation"}, key)
            tpl = template_of(item, key)
            count = _count_value(item, key)
            bmin, bmax = _box(item, key)
            seed = _seed(item, key)
            v = as_vector(item.get("velocity", [0.0, 0.0, 0.0]), f"{key}.velocity")
            mode = item.get("orientation", "random")
            if mode not in ("random", "fixed"):
                raise ConfigError(f"{key}.orientation", f"must be random or fixed, got {mode!r}")
            rb = tpl.bounding_radius
            if np.any(bmax - bmin < 2 * rb):
                raise ConfigError(f"{key}.box_max", f"the box is thinner than the bounding sphere "
                                  f"of template {tpl.name} (diameter {2 * rb:.3g} m, about its "
                                  "centre of mass)")
            p, _ = random_box(count, rb, rb, bmin, bmax, seed, key,
                              np.array(occ_pos) if occ_pos else None, occ_r or None)
            rng = np.random.default_rng([seed, 1])
            qs = (random_quaternions(rng, count) if mode == "random"
                  else np.tile([1.0, 0.0, 0.0, 0.0], (count, 1)))
            for k in range(count):
                if tpl.kind == "sphere":
                    add_sphere(tpl.material, tpl.radius, p[k], v, np.zeros(3), tpl.name)
                else:
                    bodies.append(BodyPlacement(tpl.name, p[k], qs[k], v, np.zeros(3)))
                    occ_pos.append(p[k])
                    occ_r.append(rb)
            continue
        if "generate" in item:
            check_keys(item, {"generate", "count", "material", "radius", "box_min", "box_max",
                              "seed", "velocity"}, key)
            if item["generate"] != "random_box":
                raise ConfigError(f"{key}.generate", f"unknown generator {item['generate']!r}; "
                                  "use random_box or random_bodies")
            count = _count_value(item, key)
            m = _material_name(require(item, "material", key), f"{key}.material", materials)
            r_lo, r_hi = _radius_spec(require(item, "radius", key), f"{key}.radius")
            bmin, bmax = _box(item, key)
            seed = _seed(item, key)
            v = as_vector(item.get("velocity", [0.0, 0.0, 0.0]), f"{key}.velocity")
            p, r = random_box(count, r_lo, r_hi, bmin, bmax, seed, key,
                              np.array(occ_pos) if occ_pos else None, occ_r or None)
            for k in range(count):
                add_sphere(m, float(r[k]), p[k], v, np.zeros(3), m)
            continue
        if "template" in item:
            check_keys(item, {"template", "position", "orientation", "velocity",
                              "angular_velocity", "clamped_links"}, key)
            tpl = template_of(item, key)
            p = as_vector(require(item, "position", key), f"{key}.position")
            v = as_vector(item.get("velocity", [0.0, 0.0, 0.0]), f"{key}.velocity")
            w = as_vector(item.get("angular_velocity", [0.0, 0.0, 0.0]),
                          f"{key}.angular_velocity")
            q = orientation_quaternion(item.get("orientation"), f"{key}.orientation")
            clamped = item.get("clamped_links") or []
            if clamped and tpl.kind != "fibre":
                raise ConfigError(f"{key}.clamped_links", "only fibres have links to clamp")
            n_links = tpl.shape.count if tpl.kind == "fibre" else 0
            if (not isinstance(clamped, list)
                    or any(isinstance(c, bool) or not isinstance(c, int) or not 0 <= c < n_links
                           for c in clamped)):
                raise ConfigError(f"{key}.clamped_links", f"must be a list of link indices in "
                                  f"[0, {n_links}), got {clamped!r}")
            if tpl.kind == "sphere":
                add_sphere(tpl.material, tpl.radius, p, v, w, tpl.name)
            else:
                bodies.append(BodyPlacement(tpl.name, p, q, v, w, tuple(clamped)))
                occ_pos.append(p)
                occ_r.append(tpl.bounding_radius)
            continue
        check_keys(item, {"material", "radius", "position", "velocity", "angular_velocity"}, key)
        m = _material_name(require(item, "material", key), f"{key}.material", materials)
        add_sphere(m, as_float(require(item, "radius", key), f"{key}.radius", positive=True),
                   as_vector(require(item, "position", key), f"{key}.position"),
                   as_vector(item.get("velocity", [0.0, 0.0, 0.0]), f"{key}.velocity"),
                   as_vector(item.get("angular_velocity", [0.0, 0.0, 0.0]),
                             f"{key}.angular_velocity"), m)
    parts = Particles(tuple(mats), np.array(rad, float), np.array(pos, float).reshape(-1, 3),
                      np.array(vel, float).reshape(-1, 3), np.array(omg, float).reshape(-1, 3),
                      tuple(species))
    if not templates_given:
        return parts
    if len(parts) == 0 and not bodies and not templates:
        raise ConfigError("particles", "must be a non-empty list of spheres or generators")
    return parts, tuple(bodies)


def parse_scenario(data: dict, source="scenario", text="") -> Scenario:
    """Validate a scenario mapping (see the module docstring) into a `Scenario`."""
    if not isinstance(data, dict):
        raise ConfigError(source, "the top level must be a mapping of keys")
    check_keys(data, {"dem", "materials", "interactions", "adhesion", "deck", "particles",
                      "templates"}, "")
    dem = parse_dem(require(data, "dem", ""))
    materials = parse_materials(require(data, "materials", ""))
    interactions = parse_interactions(merge_adhesion(data.get("interactions") or [],
                                                     data.get("adhesion")), materials)
    deck = parse_deck(data.get("deck"))
    if deck is not None:
        _material_name(deck.material, "deck.material", materials)
    templates = parse_templates(data.get("templates"), materials)
    particles, bodies = parse_particles(require(data, "particles", ""), materials, templates)
    sc = Scenario(dem, materials, interactions, deck, particles, source, text, templates, bodies)
    # every pair of materials that can meet needs an interaction (templates may be fed later)
    every = list(particles.material) + [templates[b.template].material for b in bodies]
    every += [t.material for t in templates.values()] * 2
    used = sorted(set(every))
    counts = {m: every.count(m) for m in used}
    for i, a in enumerate(used):
        for b in used[i:]:
            if a != b or counts[a] > 1:
                sc.interaction(a, b)
        if deck is not None:
            sc.interaction(a, deck.material)
    return sc


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario YAML file."""
    path = Path(path)
    data = load_yaml(path)
    return parse_scenario(data, str(path), path.read_text())


def scenario_from_text(text: str, source="scenario") -> Scenario:
    """Validate a scenario given as YAML text (tests, notebooks)."""
    return parse_scenario(parse_yaml(text, source), source, text)
