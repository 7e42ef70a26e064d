# CutRearrange: cut the dough with the knife, then move each piece with the gripper.
# Numbers from the original cut_rearrange.yml (reference section 2); differences are commented.
name: CutRearrange
horizon: 50
num_stages: 3
success_threshold: 0.8
physics:
  gravity: [0.0, -10.0, 0.0]      # effective -300 with the x30 factor
  gravity_factor: 30.0
  ground_friction: 0.5
  floor_height: 0.0375            # the original's 3-cell floor band at n_grid 80 (3/80)
  wall_margin: 0.0375             # 3/80
  contact_softness: 666.0
  scene_lo: [0.12, 0.0, 0.04]     # ours: covers the dough box, both slide directions, and the
  scene_hi: [0.88, 0.36, 0.96]    # rearranged pieces (z 0.11-0.89), with the wall band
  quality_multiplier: 1.25
  particle_lower_bound_cells: 1.0
  # Ours: 4 particles per cell at the cpu profile (6 elsewhere), on this task's 1.25x finer grid
  # still 1.3x LiftSpread's particles per m^3. Measured on 3 uncut doughs (the knife down and up,
  # 40 steps, as test_knife_cuts_the_dough_in_two): dough left in the blade's path 0.16-0.69%
  # (0.55-0.95% at 6), left piece 56.0-56.5% (56.1-58.1%), and the cut dough at 4 within Sinkhorn
  # 0.0086-0.0101 m of the one at 6, the same as two different samplings at 4 (0.0083-0.0101 m),
  # against 0.033-0.042 m that the cut moves it. 50-step forward + backward 1.48 -> ~1.0 s.
  particles_per_cell: [[cpu, 4.0]]
  material: {youngs_modulus: 5000.0, poisson_ratio: 0.15, yield_stress: 150.0}
tools:
  - name: knife
    shape: knife
    # Original: box (0.025, 0.2, 0.06) intersected with an equilateral prism (h 0.15, rotated ~60 deg
    # about z so an edge points down), centred at y 0.3. That solid spans y in [0.15, 0.375], the edge
    # at 0.15 with half-angle 30 deg. Ours: the same solid as a box blade whose bottom is a wedge at
    # local y = -hy, so hy = 0.1125 and the tool frame sits 0.0375 lower (edge still at y 0.15).
    size: [0.025, 0.1125, 0.06, 0.5235988]
    motion: rigid
    init_pos: [0.5, 0.2625, 0.5]
    friction: 0.0
    action: {names: [x, y, z], scale: [0.015, 0.015, 0.0]}
  - name: gripper
    shape: gripper
    # Original: finger half-extents (0.015, 0.1, 0.06) rotated 90 deg about y, gap along its local x =
    # world z. Ours: identity orientation, world-aligned half-extents, gap along local z = world z.
    size: [0.06, 0.1, 0.015]
    motion: gripper
    init_pos: [0.5, 0.10, 0.5]
    friction: 10.0
    action: {names: [x, y, z, rx, ry, rz, gap], scale: [0.015, 0.015, 0.015, 0.0, 0.0, 0.0, 0.015]}
    gap: [0.18, 0.08, 0.2]        # initial, min, max; finger centres at +-gap/2
skills:
  - {name: knife, tools: [knife], contact: [knife]}
  - {name: gripper, tools: [gripper], contact: [gripper]}
  - {name: all, tools: [knife, gripper], contact: [knife, gripper]}
camera: {center: [0.52, 0.3, 0.6], phi: -1.3, theta: 0.0, radius: 0.53, fov_deg: 60.0}
# Original contact terms differ per tool here. Knife: unsquared min distance, weight 1 (ours too).
# Gripper: squared distance from a point 0.015 inside each finger plate, clamped at 5e-5; ours: the
# squared term of the other tasks, weight 1e-3. Measured (fast preset, the 11 uncut -> cut
# configurations of train 0-29): with the squared 1e-3 knife term the knife stayed above the
# dough in 6 of 11 demos (NI 0.001; mean 0.147, 3 of 11 above 0.1); with the unsquared one, whose
# pull does not fade near the dough, NI 0.179-0.709, mean 0.483, all 11 above 0.1.
loss:
  sinkhorn_p: 1
  sinkhorn_blur: 0.001
  subsample: 500
  contact_weight: 0.001
  velocity_weight: 0.02
  contact_terms: [{tool: knife, weight: 1.0, power: 1.0}]
# Seeded (initial state, goal) generator (diffskill_ros/tasks/generators.py). Every key is
# required; unknown keys are rejected. Differences from the original cutrearrange_generator.py:
#  - the dough box rests `clearance` above our floor (original: centred at y 0.0669 with height
#    0.08, i.e. 1 cm below the n_grid-80 floor, then settled for 50 steps);
#  - particles come from the profile's density (original: 5000 explicit; kept for 'paper');
#  - one configuration = one (init stage, goal stage) pair of one drawn cut: stages 0 uncut,
#    1 cut, 2 one piece moved, 3 both moved (original triples init 3i..3i+2 / target 3i..3i+2).
generator:
  kind: cut_rearrange
  version: "2"                     # 2: 4 particles per cell at the cpu profile (physics.particles_per_cell)
  clearance: 0.002                 # m between the dough and the floor
  sampling: jittered               # original: uniform
  particles_by_profile: {paper: 5000}
  splits: {train: 1000, val: 100, test: 50}
  pairs:                           # (init stage, goal stage), one drawn uniformly per configuration
    train: [[uncut, cut], [cut, one_moved], [one_moved, both_moved]]     # single-skill pairs, as the demos
    val: [[uncut, cut], [cut, one_moved], [one_moved, both_moved]]
    test: [[uncut, both_moved], [uncut, both_moved], [uncut, both_moved], [uncut, both_moved], [uncut, one_moved]]  # eval mix 4:1
  dough_length: [0.2, 0.24]        # m, full x extent
  dough_height: 0.08               # m, full y extent
  dough_depth: [0.04, 0.08]        # m, full z extent
  dough_center_xz: [0.5, 0.5]      # m
  cut_x: [0.48, 0.52]              # m, cut plane x
  slide: [0.1, 0.13]               # m, one side (random) slides away by this in x
  target_x: [0.3, 0.7]             # m, piece target centre x
  target_z_offset: [0.3, 0.35]     # m, piece target centre z = 0.5 +- this (random sign)
  target_min_separation: 0.3       # m, between the two (x, z) targets
