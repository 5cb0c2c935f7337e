# TLIVS design optimisation: excitation frequency, unbalance (amplitude scaling) and deck
# inclination of the TLIVS, [ZS2560]'s method (L9 orthogonal design -> BP-network surrogate with
# quadratic / GP cross-checks -> Table 6 GA and DE -> re-evaluation with the real DEM -> Eq. 14
# sensitivities) over the QUICK DEM study, objective: the coupled run's ginseng recovery
# ([TLIVS] Eq. 57) at the fixed feed of 60 ginseng + 700 CCF spheres, 1.2 s.
#
# GINSENG AS EQUIVALENT SPHERES (22 +- 3 mm), not the root clumps of studies/tlivs_quick.yaml: with
# root clumps no ginseng reaches the discharge end within 1.2 s at the stage-1 amplitudes
# (0.2-0.26 mm; measured: recovery 0 in every run of the quick study, seeds 1-3), so the
# objective would be 0 at every design point. Equivalent spheres roll down the deck and reach
# it: what this study optimises is how fast rolling ginseng is carried off a short deck, a
# transport measure (docs/optimise.md), not the separation of real roots.
#
# Its DEM section is the walled 0.5 m x 0.3 m deck section that studies/tlivs_quick.yaml used
# before that study became a periodic strip (docs/studies/tlivs.md), kept so that the L9 results
# in docs/optimise.md stay reproducible, with two changes: dem.duration 1.2 s, and the feed
# box's z raised by 0.02 m (0.08 -> 0.10, 0.26 -> 0.28): at 20 deg the horizontal feed plate
# sits 0.25 sin(20 deg) = 0.0855 m above the deck frame's origin, above a feed-box floor of
# 0.08 m, so the lowest spheres would start inside the plate. With +0.02 m the box clears the
# plate by 1.5 cm at 20 deg, 3.5 cm at 15 deg and 5.7 cm at 10 deg (the drop height changes
# with the inclination: a confound of the inclination factor of a few tenths of a m/s of
# landing speed; tests/test_optimise.py checks the clearance). optimise.dem below selects the
# coupled run and the seeds.
#
# Regenerate the results (docs/optimise.md; ~15 min on 2 free cores):
#   rm -rf /tmp/tlivs_opt && python -m pipeline optimise studies/tlivs_optimise.yaml --out /tmp/tlivs_opt --workers 2
# (without the rm, finished evaluations are read from /tmp/tlivs_opt/optimise/cache).
#
# ====================== the earlier walled quick study (stage 1 and the DEM section) ======================
# Stage 1 = studies/tlivs.yaml exactly (copied below, unchanged); stage 2 is a SCALED-DOWN DEM of
# [TLIVS]'s screen. What is scaled and why (the earlier quick study's own notes):
#
#  * deck: a 0.5 m long inclined section (the paper's is 1.5 m) of 0.3 m width (paper 0.8 m) with
#    0.1 m horizontal feed and discharge sections, the paper's 15 deg and 5 mm square apertures
#    (8 mm pitch, 31 % open area), side plates, a solid second deck 0.1 m below. It is the middle
#    of the real deck: the body's centre of mass stays 0.069 m below the inclined section's centre
#    (studies/tlivs.yaml), so rotations act with their real lever arms near the centre only.
#  * ginseng: SINGLE SPHERES of the root's equivalent diameter (a tapered root of ~50 mm length
#    and ~15 mm mean diameter has the volume of a ~22 mm sphere), normal distribution 22 +- 3 mm
#    ([TLIVS]: normal size distribution). NOT the multi-sphere roots of the current quick study
#    (see the top of this file for why).
#  * CCF: coarse-grained, 3 mm spheres ([TLIVS] used 1 mm) -- still below the 5 mm aperture so
#    they can pass; 1 mm spheres would need ~30x more particles and a 3x smaller step.
#  * shear moduli reduced (studies/materials/ginseng_ccf.yaml: 5 MPa ginseng, 1 MPa CCF), as is
#    common for agricultural DEM (Horabik & Molenda 2016, Biosyst. Eng. 147:206):
#    overlaps stay small and bulk flow changes little, while the Rayleigh step grows ~ G^-1/2.
#  * an initial charge of 60 roots (~0.35 kg) and 700 CCF spheres dropped from a feed box over
#    the feed section (the paper: the mixture falls by gravity), 1.2 s of simulated time.
# Efficiency ([TLIVS] Eq. 57) is then the share of the fed ginseng discharged over the end of
# the top deck within 1.2 s: a measure of transport on this short deck, not the paper's 7 kg batch.
#
# TLIVS: the two-layer inclined vibrating screen of a ginseng harvester
# ([TLIVS], docs/references.md). Stage 1 (rigid body on springs). Tables 1-4 of the paper (physical
# parameters, springs, modes, damping) are missing from its text, so this is a physically
# consistent set built from what the text states; every value says where it comes from.
#
# What the text states and how it is used here
#   * deck 1.5 m long, 0.8 m wide, "0.04 m high" (read as the depth of the deck frame), inclined
#     15 deg, a bent plate with horizontal ends ("Dynamical model"; Fig. 2)       -> mass model below
#   * exciter: 2000 N at 293 rad/s from 0.466 kg at 0.05 m (Eq. 30 text): 0.466*0.05*293^2 = 2000 N.
#     293 rad/s = 46.63 Hz = 2798 rpm (a 2-pole 50 Hz vibration motor at 6.7 % slip); Eq. 43 also
#     uses 46.6 Hz. The "60.5 Hz" of the 3-D model section fits none of these numbers
#     (0.0233 kg m at 60.5 Hz would give 3370 N, not 2000 N) and is not used.
#   * Eq. 30: F = [0, F sin wt, F cos wt, 0, 0, 0], a force rotating in the y-z plane through the
#     centre of mass, no moment                                                     -> exciters
#   * "the stiffness of the modes moving along y, z, x increases": k_y < k_z < k_x (Table 2)
#   * the excitation lies between the 5th and 6th modes, "at least between 42 and 56 Hz"
#   * four groups of cylindrical helical springs designed to GB/T 23935-2009 (Table 2)
#   * damping ratios of Eqs. 38-39, calibrated by Eqs. 36-43 (done correctly: pipeline/damping.py)
#
# Axes: project axes = the paper's (x across, y down the deck feed -> discharge, z up). The paper's
# origin (centre of the inclined upper deck) lies 0.069 m ABOVE the centre of mass used here.
#
# Result (screenlab modal studies/tlivs.yaml): 18.5, 24.9, 29.7, 36.4, 37.3, 59.8 Hz; 46.63 Hz
# lies between modes 5 and 6, 25 % above mode 5 and 22 % below mode 6 (|f/f_n - 1|); 42-56 Hz is free
# of modes. With the 20 % margin the safe band is 44.8-47.8 Hz.
# The dominant DOFs are y, x, z, rx, rz, ry; the paper's Table 3 text has ry, y, z, x, rz, rx.
# Its order cannot be combined with its band for k_y < k_z < k_x and this body (see
# docs/studies/tlivs.md): the mode that can be pushed above the excitation is the x-ry rocking mode.

body:
  # Mass model (steel 7850 kg/m^3), point-sampled plates and bars, total 149.9 kg:
  #   upper deck, perforated 1.5 x 0.8 m x 3 mm, 5 mm holes, 35 % open          18.4 kg
  #   horizontal feed and discharge end plates 0.2 x 0.8 m x 3 mm                 7.5 kg
  #   lower (second-layer) deck, same, 0.15 m below, parallel                    18.4 kg
  #   two deck frames, 40 mm deep: 40x40x4 angles (2.42 kg/m), 2 long. + 5 cross 33.9 kg
  #   two side plates 4 mm, 1.9 m x 0.35 m, following the bent profile           41.8 kg
  #   vibration motor (2 kN class, ~15 kg) + mount 5 kg, at the centre of mass   20.0 kg
  #   four spring upper brackets, 2.5 kg each                                    10.0 kg
  # Centre of mass on the mid-plane, 0.069 m below the upper deck's centre.
  mass: 150.0                         # kg
  # Inertia tensor about the centre of mass from the same model [kg m^2]. I_yz = -int(y z dm) > 0
  # because the deck falls as y grows (z = -y tan 15 deg): the incline couples ry and rz.
  # ([TLIVS] Eq. 27 keeps only J_x, J_y, J_z: principal values 16.7, 39.1, 53.2.)
  inertia:
    - [39.1, 0.0, 0.0]
    - [0.0, 19.1, 9.0]
    - [0.0, 9.0, 50.8]

# Spring groups. Positions from the centre of mass [m]: x = +-0.48 (brackets 7 cm outside the side
# plates at +-0.41), y = +-0.55 (inboard of the deck ends, which lie at +-0.72 for the inclined part),
# z = the springs' mid-height (elastic centre): seats 0.05 m below the side plates' lower edge, which
# follows the incline, so the feed-end springs sit higher (-0.184) than the discharge-end ones (-0.478).
# Numbering as the paper's Eq. 38: springs 1 and 4 at the discharge end, 2 and 3 at the feed end.
#
# Stiffness per group [N/m] (see spring_design below):
#   k_z = 3 x 4.3611e5 = 1.3083e6 (axial rate of three springs G d^4 / (8 D^3 n));
#   k_y = 3 x 2.1041e5 = 6.3122e5 (their lateral rate, ends held parallel, equivalent-column model);
#   k_x = k_y + 1.2e6 = 1.8312e6: a round helical spring is equally stiff in x and y, so the text's
#         k_x > k_z cannot come from it; each group gets a transverse (x) buffer of 1.2e6 N/m.
#         This value is CHOSEN (not derived) so that mode 5 and mode 6 sit 20 % or more from 46.6 Hz.
# Damping per group [N s/m]: energy-equivalent calibration, [TLIVS] Eqs. 36-43 done correctly
# (python -m pipeline.damping studies/tlivs.yaml): c_z1 = 1.9581e-4; Eq. 38: c_x = 0.05 c_z1,
# c_y = 0.5 c_z1, c_z = c_z1 at the discharge end and 5 c_z1 at the feed end. The paper's own value
# c_z1 = 1.05e-4 (Eq. 43 with omega in Hz, after Eq. 42's wrong cycle integral) is 0.54 of this.
# Both give modal damping ratios of order 1e-8: the calibrated dampers are negligible.
springs:
  - name: "1 discharge left"
    position: [-0.48, 0.55, -0.478]
    stiffness: [1.8312e6, 6.3122e5, 1.3083e6]
    damping: [9.7906e-6, 9.7906e-5, 1.9581e-4]
  - name: "2 feed left"
    position: [-0.48, -0.55, -0.184]
    stiffness: [1.8312e6, 6.3122e5, 1.3083e6]
    damping: [9.7906e-6, 9.7906e-5, 9.7906e-4]
  - name: "3 feed right"
    position: [0.48, -0.55, -0.184]
    stiffness: [1.8312e6, 6.3122e5, 1.3083e6]
    damping: [9.7906e-6, 9.7906e-5, 9.7906e-4]
  - name: "4 discharge right"
    position: [0.48, 0.55, -0.478]
    stiffness: [1.8312e6, 6.3122e5, 1.3083e6]
    damping: [9.7906e-6, 9.7906e-5, 1.9581e-4]

exciters:
  # One vibration motor, shaft along x through the centre of mass (Eq. 30 has no moment). Its
  # unbalance sits along z cos(wt) + y sin(wt): screenlab's e1 = +z, e2 = axis x e1 = -y, so
  # sense -1 gives F = 2000 N [0, sin wt, cos wt] exactly as Eq. 30.
  - kind: unbalance
    name: vibration motor (Eq. 30)
    mass: 0.466                       # kg, rotating mass ("3-D model" section)
    radius: 0.05                      # m
    frequency_hz: 46.6324             # Hz = 293 rad/s / (2 pi), the nameplate speed
    axis: [1, 0, 0]
    sense: -1
    position: [0, 0, 0]               # m, through the centre of mass
    phase_rad: 0

stage1:
  sweep_hz: [1, 90]
  resonance_margin: 0.2               # the safe band: at least 20 % from every mode
  points:                             # m from the centre of mass
    deck_centre: [0, 0, 0.069]        # the paper's origin
    feed_end: [0, -0.924, 0.263]      # upper deck, feed edge of the horizontal feed plate
    discharge_end: [0, 0.924, -0.125] # upper deck, discharge edge of the horizontal discharge plate
    discharge_corner: [0.4, 0.924, -0.125]

# Data used by the checks in tests/test_seed000.py and by `python -m pipeline.damping`
# (screenlab's stage 1 reads only body, springs, exciters, stage1).
damping_calibration:                  # [TLIVS] Eqs. 36-43, prototype working data ("46.6 Hz")
  feed_mass_per_cycle: 0.132          # kg, m_f
  discharge_speed: 0.08               # m/s, v
  amplitude: 0.012                    # m, A1 (spring 1, z) as measured on the prototype
  frequency_hz: 46.6                  # Hz, omega0 = 2 pi 46.6 rad/s in the balance
  structural_share: 0.05              # Eq. 36: 5 % of the feed's kinetic energy
  ratios: {cx: 0.05, cy: 0.5, cz_feed: 5.0, xy_weight: 0.02, feed_velocity_sq: 1.5}  # Eqs. 38-39
  feed_springs: [1, 2]                # 0-based: the paper's springs 2 and 3

spring_design:                        # GB/T 23935-2009 style cylindrical helical compression spring
  springs_per_group: 3
  wire_diameter: 0.025                # m, d (60Si2MnA)
  mean_diameter: 0.125                # m, D (index C = 5)
  active_coils: 4.5                   # n (helix angle 8.4 deg with 1.5 d of closed ends)
  free_length: 0.30                   # m, H0 (H0/D = 2.4 < 5.3: no buckling with fixed ends)
  shear_modulus: 78.5e9               # Pa, G (spring steel, GB/T 23935)
  youngs_modulus: 206.0e9             # Pa, E
  transverse_buffer: 1.2e6            # N/m per group along x (chosen, see springs above)
  # static load per spring 150*9.81/12 = 123 N -> 0.28 mm deflection: this is not an isolating
  # suspension, but "excitation below mode 6" (the paper) cannot be had with a soft one.


# --- Stage 2 (DEM), scaled as described at the top --------------------------------------------
dem:
  duration: 1.2                   # s
  time_step: 1.2e-5               # s = 17 % of the CCF Rayleigh step ([TLIVS]: 5 %); the largest
                                  # step with >= 10 steps per Hertz contact at 6 m/s impacts
  output_interval: 0.02           # s, frames for stage 3
  check_interval: 0.001           # s, accounting checks (event time resolution)
  checkpoint_interval: 0.5        # s simulated
  threads: 1                      # one run per core
materials_file: materials/ginseng_ccf.yaml
deck:
  material: steel
  length: 0.5                     # m, inclined section (paper 1.5 m)
  width: 0.3                      # m (paper 0.8 m)
  inclination_deg: 15             # [TLIVS]
  thickness: 0.003                # m
  apertures: {diameter: 0.005, pitch: 0.008, pattern: square}   # [TLIVS]: 5 mm holes
  bent: {feed_length: 0.1, discharge_length: 0.1}              # horizontal ends ([TLIVS] Fig. 2)
  side_walls: true                # side plates
  end_walls: feed                 # back plate of the feed end
  stack: [{offset: [0, 0, -0.1], apertures: null}]             # second deck, collects the fines
  centre_of_mass: [0, 0, -0.069]  # m: body centre 0.069 m below the inclined section's centre
  bed_height: 0.06                # m, bed layer for the stage-3 distribution measures
feed:
  box_min: [-0.14, -0.335, 0.10]  # m, deck frame: over the horizontal feed section (quick study + 0.02 m in z, see the top)
  box_max: [0.14, -0.19, 0.28]   # (quick study + 0.02 m in z)
  seed: 1
  species:
    - {name: ginseng, material: ginseng, count: 60,
       diameter: {mean: 0.022, std: 0.003, min: 0.014, max: 0.030}}
    - {name: ccf, material: ccf, count: 700,
       diameter: {mean: 0.003, std: 0.0002, min: 0.0026, max: 0.0034}}
runs: [x, y, z, rx, ry, rz, coupled]
# ====================== end of the earlier walled quick study ======================

# --- Optimisation ---------------------------------------------------------------------------------
# Variables (3 factors at 3 levels; the middle level of each is the present design):
#
#  * f_hz = exciters[0].frequency_hz: 42 / 46.63 / 51.2 Hz (+-4.6 Hz about the nameplate 46.63 Hz).
#    [TLIVS] puts the excitation between modes 5 and 6 and keeps "at least 42-56 Hz" free of modes.
#    Modes of this stage-1 model: 18.48, 24.91, 29.73, 36.40 (rx), 37.34, 59.80 Hz. Margins
#    |f/f_n - 1| to the nearest mode: 42 Hz -> 12.5 % above mode 5 and 15.4 % above the rx mode 4
#    (the only one of the two that this symmetric, y-z-plane excitation drives); 51.2 Hz -> 14.4 %
#    below mode 6 (ry, not driven by the symmetric force). Both ends stay > 12 % from every mode but
#    are OUTSIDE the 20 % safe band (44.8-47.8 Hz) that stage 1 reports: a wider band would either
#    enter the 42 Hz paper limit or make the effect hard to see against the DEM scatter. Near 42 Hz
#    the rx (pitch) response grows: 0.24 mrad vs 0.12 mrad at 46.6 Hz (stage 1, mass 0.466 kg).
#  * m_unb_kg = exciters[0].mass: 0.3495 / 0.466 / 0.5825 kg (x 0.75 / 1 / 1.25), the amplitude
#    scaling: far above the y and z modes the centre's amplitude is ~ m r / M, so it scales with
#    the unbalance mass (z 0.196 / 0.262 / 0.327 mm at 46.6 Hz). For an unbalance motor the FORCE
#    is m r (2 pi f)^2: it also scales with frequency^2 (1217 N at 42 Hz / 0.35 kg ... 3014 N at
#    51.2 Hz / 0.58 kg), while the amplitude changes little with f away from a mode; the peak
#    acceleration (~ amplitude x (2 pi f)^2, the throw) grows with both. The dem evaluator reports
#    amplitude_y_mm, amplitude_z_mm, pitch_mrad and peak_acceleration_g of every point.
#    Time step: the quick study's 1.2e-5 s is the largest with >= 10 steps per Hertz contact at
#    its impact speeds; at the (42 Hz, 0.5825 kg, 20 deg) point the deck moves a little faster
#    (largest amplitude, near the rx mode) and the engine refuses it by a hair (9.99 steps): the
#    dem evaluator then runs that point with the largest accepted step, 1.19e-5 s (output
#    time_step_s); every other design point runs with 1.2e-5 s.
#  * incl_deg = deck.inclination_deg: 10 / 15 / 20 deg. Only the DEM deck tilts; the stage-1 body
#    (inertia tensor, spring positions of studies/tlivs.yaml, built for 15 deg) is kept, as if the
#    deck were re-mounted at another angle in the same frame.
#
# Objective: maximise `recovery`, the coupled run's ginseng recovery, MEAN over two feed seeds
# (optimise.dem.seeds). The quick study's run-to-run scatter of recovery is +-0.02-0.08 (docs/studies/tlivs.md),
# so one seed per point would let noise pick the optimum; with two, the report gives each point's
# std, the pooled scatter, and compares every factor's range with it (scatter_analysis).
# Cost: one evaluation = stage 1 + 2 coupled DEM runs of ~50 s each on one core (plus Taichi
# start-up); the L9 design is 9 evaluations, the re-evaluated optima <= 3, the present design 1:
# budget 13, ~12-15 min with --workers 2 on 2 free cores.
# Surrogates: 9 points, split 7 train / 2 test ([ZS2560]'s 20/7 ratio, test_fraction 0.2222); with
# 7 training points the quadratic cross-check falls back to linear + squares (7 terms: it then
# interpolates) -- the test errors say how far any surrogate can be trusted.
# Search and sensitivity as studies/zs2560_optimise.yaml (Table 6 GA, DE cross-check, Eq. 14 with
# 1 % steps) except: no infill rounds and no real-model finite differences (sensitivity.real:
# false). A 1 % step of a chaotic DEM gives a difference dominated by the run-to-run scatter
# (+-0.05 against an expected change of ~0.01), at 3 more evaluations (~4 min): the range analysis
# against the scatter is the honest real-model factor effect here.
optimise:
  evaluator: dem
  dem:
    runs: [coupled]                   # the objective's run (the seven-run quick study is 7x dearer)
    seeds: [1, 2]                     # feed seeds per design point (run folders coupled_s1, coupled_s2)
    threads: 1                        # one Taichi thread per run; --workers 2 runs two evaluations at once
  variables:
    - {name: f_hz, path: "exciters[0].frequency_hz", bounds: [42.0, 51.2], levels: [42.0, 46.6324, 51.2]}
    - {name: m_unb_kg, path: "exciters[0].mass", bounds: [0.3495, 0.5825], levels: [0.3495, 0.466, 0.5825]}
    - {name: incl_deg, path: "deck.inclination_deg", bounds: [10.0, 20.0], levels: [10.0, 15.0, 20.0]}
  objective: {name: recovery, sense: maximise}
  design: {kind: orthogonal, array: L9, n_levels: 3}   # L9(3^4): 3 factors + one empty column (noise)
  surrogate: {hidden: null, test_fraction: 0.2222, restarts: 8, reg: 1.0e-3, trust_factor: 2.0, seed: 0}
  search: {population: 200, generations: 200, p_crossover: 0.8, p_mutation: 0.1, n_bits: 16, seed: 0,
           refine_rounds: 0}
  sensitivity: {step_fraction: 0.01, real: false}
  budget: 13
