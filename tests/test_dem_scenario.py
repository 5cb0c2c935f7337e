"""Scenario interface: the binding keys of issue 3 run through `screenlab dem` and write
DIR/particles.parquet with the binding columns; bad input gives one line and exit code 2."""

import math

import numpy as np
import pandas as pd
import pytest

from pipeline.cli import main
from pipeline.config import ConfigError
from pipeline.dem import choose_time_step, hertz_impact, rayleigh_step, sphere_mass
from pipeline.scenario import random_box, scenario_from_text

BINDING = """\
dem: {duration: 0.00002, time_step: 1.0e-8, output_interval: 1.0e-6, gravity: [0, 0, 0]}
materials:
  alumina: {density: 4000, youngs_modulus: 3.8e11, poisson: 0.23}
  iron: {density: 7000, youngs_modulus: 1.0e11, poisson: 0.25}
interactions:
  - {materials: [alumina, iron], restitution: 0.98, friction: 0.092, rolling_friction: 0.0}
deck:
  material: iron
  length: 0.2            # m along y
  width: 0.2             # m along x
  inclination_deg: 0     # about x; the deck descends towards +y
  apertures: null        # or {diameter: 0.005, pitch: 0.010, pattern: square}
  motion: null           # or {harmonics: [{dof: z, amplitude: 0.001, frequency_hz: 46.6, phase_rad: 0}]}
particles:
  - {material: alumina, radius: 0.0025, position: [0, 0, 0.0026], velocity: [0, 0, -3.9], angular_velocity: [0, 0, 0]}
"""


def test_cli_dem_writes_binding_parquet(tmp_path):
    import taichi as ti

    cfg = tmp_path / "s.yaml"
    cfg.write_text(BINDING)
    out = tmp_path / "out"
    try:
        assert main(["dem", str(cfg), "--out", str(out), "--quiet"]) == 0
    finally:
        ti.reset()
    df = pd.read_parquet(out / "particles.parquet")
    assert list(df.columns) == ["time", "id", "x", "y", "z", "vx", "vy", "vz", "wx", "wy", "wz"]
    assert len(df) == 21 and df["time"].iloc[-1] == pytest.approx(2e-5)
    # free flight for the first 0.1 mm / 3.9 m/s = 25.6 us: z = 0.0026 - 3.9 t exactly
    first = df[df["time"] <= 1e-5]
    assert np.allclose(first["z"], 0.0026 - 3.9 * first["time"], atol=1e-12)
    assert (out / "config.yaml").read_text() == BINDING
    assert "config_sha256" in (out / "provenance.json").read_text()
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]  # atomic: no leftovers


@pytest.mark.parametrize("edit, key", [
    (("material: alumina, radius", "material: glass, radius"), "particles[0].material"),
    (("apertures: null ", "apertures: {diameter: 0.02, pitch: 0.01} "), "deck.apertures.diameter"),
    (("time_step: 1.0e-8", "time_step: 1.0e-6"), "dem.time_step"),
    (("restitution: 0.98", "restitution: 1.5"), "interactions[0].restitution"),
    (("length: 0.2 ", "lenght: 0.2 "), "deck.lenght"),
    (("motion: null ", "motion: {harmonics: [{dof: w, amplitude: 0.001, frequency_hz: 46.6}]} "),
     "deck.motion.harmonics[0].dof"),
    (("motion: null ", "motion: {harmonics: [{dof: z, amplitude: 0.001, frequency_hz: 46.6}], start: 0.1} "),
     "deck.motion.ramp"),
])
def test_bad_scenario_one_line_exit_2(tmp_path, capsys, edit, key):
    text = BINDING.replace(*edit)
    assert text != BINDING
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(text)
    assert main(["dem", str(cfg), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"screenlab: error: {key}:")


def test_unstable_time_step_message_names_the_limit():
    """1e-6 s against a 6.1 us sphere-sphere contact at 7.8 m/s (2 x 3.9): refused with the bound."""
    sc = scenario_from_text(BINDING.replace("time_step: 1.0e-8", "time_step: 1.0e-6"))
    with pytest.raises(ConfigError) as err:
        choose_time_step(sc, [])
    assert "unstable time step" in str(err.value) and "need >= 10" in str(err.value)


def test_time_step_estimate_and_rayleigh():
    """Rayleigh step of the bench bead (docs/benchmarks.md: 5 % = 8.12 us) and the impact-speed estimate."""
    G = 5e6 / (2 * 1.3)
    assert 0.05 * rayleigh_step(0.002, 1100, G, 0.3) == pytest.approx(8.12e-6, rel=2e-3)
    sc = scenario_from_text(BINDING.replace("gravity: [0, 0, 0]", "gravity: [0, 0, -9.81]")
                            .replace("time_step: 1.0e-8", "rayleigh_fraction: 0.01"))
    info = choose_time_step(sc, [])
    height = (0.0026 + 0.0025) - (0.0026 - 0.0025)  # no plates given: the sphere's own extent
    v_p = 3.9 + math.sqrt(2 * 9.81 * height)
    assert info.v_impact_wall == pytest.approx(v_p, rel=1e-9)
    m = sphere_mass(0.0025, 4000)
    tc_pp = hertz_impact(m / 2, 0.00125, 1 / (2 * (1 - 0.23**2) / 3.8e11), 2 * v_p)[2]
    assert info.t_contact == pytest.approx(tc_pp, rel=1e-9)


def test_random_box_generator_no_overlap_and_reproducible():
    p, r = random_box(300, 0.001, 0.002, [0, 0, 0], [0.05, 0.05, 0.03], seed=4)
    d = np.linalg.norm(p[:, None] - p[None], axis=2) + np.eye(300)
    assert np.all(d >= r[:, None] + r[None] - 1e-15)
    assert np.all(p - r[:, None] >= 0) and np.all(p + r[:, None] <= [0.05, 0.05, 0.03])
    p2, r2 = random_box(300, 0.001, 0.002, [0, 0, 0], [0.05, 0.05, 0.03], seed=4)
    assert np.array_equal(p, p2) and np.array_equal(r, r2)
    with pytest.raises(ConfigError):
        random_box(500, 0.004, 0.004, [0, 0, 0], [0.05, 0.05, 0.03], seed=1)


def test_vtk_output(tmp_path):
    """--vtk writes one legacy VTK polydata file per output time with every sphere."""
    import taichi as ti

    from kernels import init_taichi
    from pipeline.dem import run_scenario

    init_taichi()
    try:
        sc = scenario_from_text(BINDING.replace("duration: 0.00002", "duration: 0.000002"))
        run_scenario(sc, tmp_path, vtk=True)
    finally:
        ti.reset()
    files = sorted((tmp_path / "vtk").glob("particles_*.vtk"))
    assert len(files) == 3
    text = files[-1].read_text().splitlines()
    assert text[0].startswith("# vtk DataFile") and "POINTS 1 double" in text
    z = float(text[text.index("POINTS 1 double") + 1].split()[2])
    assert z == pytest.approx(0.0026 - 3.9 * 2e-6, abs=1e-12)
