# GatherTransport (the code's GatherMove-v1): gather the scattered dough with the gripper, then
# transport it onto the cutting board with the spatula. Numbers from the original gather_move.yml
# (reference section 2); differences are commented.
name: GatherTransport
horizon: 50
num_stages: 2
success_threshold: 0.65
physics:                          # "same as LiftSpread": n_grid 64, yield 200, ground friction 1.5, g -20 (x30)
  gravity: [0.0, -20.0, 0.0]
  gravity_factor: 30.0
  ground_friction: 1.5
  floor_height: 0.046875          # the original's 3-cell floor band at n_grid 64
  contact_softness: 666.0
  scene_lo: [0.08, 0.0, 0.26]     # ours: the cpu grid covers the scatter (x 0.62-0.78, z 0.36-0.64),
  scene_hi: [0.88, 0.40, 0.74]    # the spatula's path and the board (x 0.13-0.53), with the wall band
  material: {youngs_modulus: 5000.0, poisson_ratio: 0.15, yield_stress: 200.0}
tools:
  - name: gripper
    shape: gripper
    # Original: finger half-extents (0.015, 0.09, 0.05) rotated by (0.5, 0.5, -0.5, 0.5), gap along its
    # local x = world z. Ours: identity orientation with the world-aligned half-extents, gap along
    # local z = world z (same geometry).
    size: [0.09, 0.05, 0.015]
    motion: gripper
    init_pos: [0.7, 0.06, 0.5]
    friction: 1.0
    # Original scale (0.015, 0, 0.015, 0, 0, 0.1, 0.03): x, z translation, yaw about its local z (which
    # is world -y), gap. With our identity orientation the yaw is about local y: rz's 0.1 moves to ry
    # (the sign of the yaw action flips; the magnitude is the same).
    action: {names: [x, y, z, rx, ry, rz, gap], scale: [0.015, 0.0, 0.015, 0.0, 0.1, 0.0, 0.03]}
    gap: [0.4, 0.05, 1.0]         # initial, min, max; finger centres at +-gap/2
    collides_with: [board]
  - name: spatula
    shape: box
    size: [0.07, 0.02, 0.07]      # original (0.07, 0.07, 0.02) rotated 90 deg about x -> world-aligned
    motion: rigid
    init_pos: [0.7, 0.01, 0.5]    # top at y 0.03, below the floor band: the dough rests on the floor over it
    friction: 50.0
    action: {names: [x, y, z, rx, ry, rz], scale: [0.01, 0.01, 0.0, 0.0, 0.0, 0.05]}
    collides_with: [board]
  - name: board
    shape: box
    size: [0.2, 0.04, 0.28]       # top at y 0.09, x in [0.13, 0.53]
    motion: static
    init_pos: [0.33, 0.05, 0.5]
    friction: 5.0
skills:
  - {name: gripper, tools: [gripper], contact: [gripper]}
  - {name: spatula, tools: [spatula], contact: []}          # original: no contact term for the spatula
  - {name: all, tools: [gripper, spatula], contact: [gripper]}
camera: {center: [0.55, 0.0, 0.5], phi: -0.85, theta: 0.0, radius: 0.75, fov_deg: 60.0}
loss: {sinkhorn_p: 1, sinkhorn_blur: 0.001, subsample: 500, contact_weight: 0.001, velocity_weight: 0.0}
# Seeded (initial state, goal) generator (diffskill_ros/tasks/generators.py). Every key is
# required; unknown keys are rejected. Differences from the original gathermove_generator.py:
#  - the scatter is sampled just above the floor instead of 0.1 m higher and dropped for 10 steps;
#  - the gathered state (original: a scripted gripper closing twice, simulated) is a geometric
#    proxy until the simulator is available: a dome on the floor over the spatula, centred under
#    the gripper, holding the scatter's particles with the scatter's nominal volume
#    (`gathered: proxy`; `simulated` is reserved for the scripted-gripper version);
#  - the board spheres draw r and x uniformly over the original's linspace ranges and rest
#    `clearance` above the board top (original: 1 cm inside the board).
generator:
  kind: gather_transport
  version: "2"                     # 2: 20 particles per clump at the cpu and tiny profiles
  clearance: 0.002                 # m between the dough and the surface it rests on
  sampling: jittered               # sphere / dome sampling; original: uniform
  particles_by_profile: {}         # explicit counts per profile name (board spheres); else density
  splits: {train: 1000, val: 100, test: 50}
  pairs:                           # (init kind, goal kind), one drawn uniformly per configuration
    train: [[scatter, gathered], [scatter, board_sphere], [gathered, board_sphere]]
    val: [[scatter, gathered], [scatter, board_sphere], [gathered, board_sphere]]
    test: [[scatter, board_sphere]]   # the original's eval pairs: scatter -> sphere on the board
  scatter_xz_lo: [0.64, 0.38]      # m, seed box (x, z), original pos_min
  scatter_xz_hi: [0.76, 0.62]      # m, original pos_max
  scatter_height: [0.003, 0.008]   # m, seed y above floor + clearance (original y 0.02-0.035, +0.1, dropped)
  n_seeds: 40
  copies_per_seed: 50              # 2000 particles, as the original (the paper profile)
  # Ours: 800 particles at the cpu profile (and tiny). 2000 particles in the scatter's ~1.5e-4 m^3
  # are ~120 per cpu cell, 20x the other tasks' 6; the 50-step forward + backward costs ~2.5x
  # less at 800. Measured (4 scatters, the scripted gripper of tasks/gather_sim.py, 70 steps):
  # the gathered dough of 800 particles (a subset of the 2000's clumps) is within Sinkhorn
  # 0.0020-0.0025 m of the 2000's, against 0.0024-0.0033 m between two disjoint 800-subsets and
  # 0.046-0.059 m that the gripper moves it; extents agree within 1.3 cm (docs/SIMULATOR.md).
  copies_per_seed_by_profile: {cpu: 20, tiny: 20}
  sigma: 0.004                     # m
  y_noise_scale: 0.2
  seed_volume: 3.8147e-6           # m^3, nominal dough volume per clump: one original grid cell (1/64)^3
  gathered: proxy                  # or simulated: the scripted gripper in the simulator (tasks/gather_sim.py), ~20 s per configuration
  mound_aspect: 0.6                # dome height / dome radius of the gathered proxy
  sphere_radius: [0.04, 0.07]      # m, board-sphere goals
  board_sphere_x: [0.36, 0.40]     # m
