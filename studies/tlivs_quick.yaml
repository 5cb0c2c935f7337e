# TLIVS quick study: the default study (README, command 1). Stage 1 = studies/tlivs.yaml exactly (copied
# below, unchanged); stage 2 is a SCALED-DOWN DEM of [TLIVS]'s screen, sized so that eta -- the ginseng
# screened out over the discharge end over the ginseng fed ([TLIVS] Eq. 57) -- is measured once it has
# levelled off for every driven DOF but the slowest, and so that all its runs, three seeds of each,
# finish within 15 minutes on 2 cores (docs/studies/tlivs.md).
# What is scaled and why:
#
#  * deck: a 0.25 m inclined section (the paper's is 1.5 m), 15 deg, with the horizontal feed section
#    of [TLIVS] Fig. 2 (0.06 m) and NO horizontal discharge section, the paper's 5 mm square apertures
#    (8 mm pitch), and NO second deck: a CCF sphere through the apertures is screened out and leaves
#    the simulation at once (falling on to a second deck measures nothing here, and those falls set off
#    most of the neighbour-list builds: docs/benchmarks.md). PERIODIC ACROSS ITS WIDTH: an 80 mm strip (10
#    pitches) standing for the middle of a wide deck, no side plates. 80 mm is more than the longest
#    root (64 mm) and three neighbour cells (3 x 20 mm). The body's centre of mass stays 0.069 m below
#    the inclined section's centre (studies/tlivs.yaml).
#    Why this length and no discharge flat: the bed moves at ~0.04-0.05 m/s, so a 0.3 m incline with a
#    0.04 m flat end (the design before) left eta rising at the 7 s cap, where its seed-to-seed scatter
#    is largest. On a flat section y alone does not convey (a horizontal harmonic motion moves nothing
#    forward without a throw): with a short flat discharge end, the roots that y brings down the incline
#    stop on it, which a 1.5 m deck's stream of roots behind them would push off. The flat feed end and
#    its back plate are kept ([TLIVS] Fig. 2), but the charge no longer lands there (below).
#  * ginseng: 48 multi-sphere tapered roots ([TLIVS]'s multi-ball model; its Table 7 is missing): a
#    straight tap root, head radius 9 mm and tip radius 3 mm at the mean length of 50 mm ([TLIVS]:
#    "the average length of ginseng is 50 mm"), 10 overlapping spheres (pipeline/templates.py
#    tapered_root), 6.4 g at 1050 kg/m^3. Lengths normal 50 +- 7 mm truncated to 36-64 mm ([TLIVS]:
#    normal size distribution), in 5 size classes, each root scaled geometrically with its length.
#    0.31 kg, 3.9 kg per metre of width (the paper's batch: 8.8 kg/m over a 6x longer deck); eta moves
#    in steps of ~1/48.
#    Why 48 and not 24 (an earlier design): with 24 roots the share that rolls off as the charge lands
#    scattered so that y's difference from the still deck was not resolved with three seeds (+0.46,
#    adjusted p 0.028); with 48 it is 0-0.10 of the roots (docs/studies/tlivs.md).
#  * CCF: coarse-grained, 3 mm spheres ([TLIVS] used 1 mm) -- still below the 5 mm aperture so they
#    can pass; 800 of them (2.8 g), a thin layer among the roots. 1 mm spheres would need ~30x more
#    particles and a 3x smaller step.
#  * shear moduli reduced (studies/materials/ginseng_ccf.yaml: 5 MPa ginseng, 1 MPa CCF), as is common
#    for agricultural DEM (Horabik & Molenda 2016, Biosyst. Eng. 147:206): overlaps stay small and
#    bulk flow changes little, while the Rayleigh step grows ~ G^-1/2.
#  * the charge FED over about 1 s (feed.rate 0.32 kg/s in batches every 0.1 s, the species mixed)
#    from a low box over the UPPER PART OF THE INCLINE, 0.015-0.115 m below the crest and 0.06-0.16 m
#    above the deck's centre (the paper: the mixture falls by gravity, on to its feed section).
#    Why there: z and rx convey nothing on a flat plate, and y little, so a root that lands on the
#    flat feed end stays there; with the charge landing on the flat end and the crest (the design
#    before), how many roots landed on the flat set z's eta, and its difference from the still deck
#    was not resolved with three seeds (+0.16, adjusted p 0.13; docs/studies/tlivs.md).
#  * the DRIVE STARTS AT 2 s (dem.drive_start, growing to full amplitude over dem.drive_ramp
#    0.1 s): the deck stands still while the charge lands and comes to rest, so the runs of one seed
#    are one and the same run, bit for bit, until 2 s. The roots that slide and roll off the incline
#    as they land (0-0.10 of them) are then the same in every run of a seed, and cancel from the
#    paired differences; with the drive running as the charge landed on the incline, that share
#    scattered by itself (0.04-0.28 on the still deck) and no difference was resolved. It models a
#    screen started under load.
#    Every DOF is compared with the still deck run by run. Each run until all the ginseng has left
#    the top deck, at most 36 s: y and the coupled motion carry the ginseng off by 7.5-11 s (a root
#    that bounces back on to the flat feed end stays there under y), z brings the roots down at
#    4-10 mm/s, unevenly from seed to seed: by 30 s the slowest of six seeds had 0.70 of them off,
#    and three seeds resolved z in only 11 of the 20 triples of six; by 36 s 0.89-1.00 of them, and
#    every triple resolves it (docs/studies/tlivs.md). report.eta_at gives every run's eta at 36 s.
#  * x, ry and rz: stage 1 leaves them still (the machine is symmetric and the exciter's force passes
#    through the centre of mass), so their three runs share one still-deck run, the reference; ry and
#    rz cannot be driven on a periodic strip anyway (their motion varies across the width). To study
#    what an x motion WOULD do, add an `imposed:` what-if, e.g. imposed: {x: {amplitude: 2.0e-4}}.
#  * no adhesion by default: `adhesion: true` adds JKR between ginseng and CCF (5 J/m^2, assumed;
#    materials file). It changes the CCF's screening more than any DOF does (docs/studies/tlivs.md),
#    so its surface energy needs a calibration first.
#  * seeds: three (`seeds:` below; `--seeds` overrides): the differences from the still deck are
#    tested pair by pair (paired t, Holm over the four DOFs; docs/studies/tlivs.md has the result).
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
  duration: 36.0                  # s, the longest a run may last
  until: {product_fraction: 1.0}  # stop once all the ginseng has left the top deck
  time_step: 1.2e-5               # s = 17 % of the CCF Rayleigh step ([TLIVS]: 5 %); the largest
                                  # step with >= 10 steps per Hertz contact at 6 m/s impacts
  output_interval: 0.05           # s, frames for stage 3
  check_interval: 0.001           # s, accounting checks (event time resolution)
  checkpoint_interval: 1.0        # s simulated
  threads: 1                      # one run per core
  drive_start: 2.0                # s: the deck stands still while the charge lands (see the top)
  drive_ramp: 0.1                 # s: then its motion grows to full amplitude
materials_file: materials/ginseng_ccf.yaml
deck:
  material: steel
  length: 0.25                    # m, inclined section (paper 1.5 m)
  width: 0.08                     # m, a periodic strip (10 x 8 mm pitch; paper 0.8 m)
  periodic_width: true
  inclination_deg: 15             # [TLIVS]
  thickness: 0.003                # m
  apertures: {diameter: 0.005, pitch: 0.008, pattern: square}   # [TLIVS]: 5 mm holes
  bent: {feed_length: 0.06, discharge_length: 0.0}             # horizontal feed end ([TLIVS] Fig. 2)
  side_walls: false               # periodic across the width
  end_walls: feed                 # back plate of the feed end
  centre_of_mass: [0, 0, -0.069]  # m: body centre 0.069 m below the inclined section's centre
  bed_height: 0.06                # m, bed layer for the stage-3 distribution measures
feed:
  box_min: [-0.04, -0.11, 0.06]   # m, deck frame: over the incline's upper part (it spans
  box_max: [0.04, -0.01, 0.16]    # y = -0.125 to 0.125 m; the crest is at -0.125)
  seed: 1
  rate: 0.32                      # kg/s: the 0.31 kg charge in about 1 s
  interval: 0.1                   # s between feed batches
  species:
    - {name: ginseng, material: ginseng, count: 48, classes: 5,
       length: {mean: 0.05, std: 0.007, min: 0.036, max: 0.064},
       shape: {kind: root, head_radius: 0.009, tip_radius: 0.003}}
    - {name: ccf, material: ccf, count: 800,
       diameter: {mean: 0.003, std: 0.0002, min: 0.0026, max: 0.0034}}
runs: [x, y, z, rx, ry, rz, coupled]
seeds: [1, 2, 3]                  # three charges: the differences from the still deck are paired
report:
  product: ginseng
  fines: ccf
  eta_at: 36.0                    # s: eta of every run at one time, whatever its stop
  compare: ["product_recovery_at [-]"]   # the differences table tests eta at 36 s (one Holm family)
