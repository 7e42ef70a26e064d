# Lift (single stage): lift the sphere of dough with the spatula onto the cutting board.
# Same tools, physics and sim as LiftSpread (original single_stage/lift.yml); the original capacity
# was 10000 particles (ours: the profile's max_particles). Differences are commented.
name: Lift
horizon: 50
num_stages: 1
success_threshold: 0.7
physics:
  gravity: [0.0, -20.0, 0.0]
  gravity_factor: 30.0
  ground_friction: 1.5
  floor_height: 0.046875          # the original's 3-cell floor band at n_grid 64
  contact_softness: 666.0
  scene_lo: [0.04, 0.0, 0.26]     # the grid covers only this box in the cpu profile
  scene_hi: [0.84, 0.40, 0.74]
  material: {youngs_modulus: 5000.0, poisson_ratio: 0.15, yield_stress: 200.0}
tools:
  - name: rolling_pin
    shape: capsule
    size: [0.15, 0.03]            # half length, radius; axis along world z
    motion: rolling
    init_pos: [0.3, 0.25, 0.5]
    friction: 0.9
    # The original's 6-dim layout had two zero-scale dims; we drop them (4 dims).
    action: {names: [spin, yaw, dy, slide], scale: [0.7, 0.005, 0.005, 0.005]}
    pos_lower: [0.0, 0.16, 0.0]
    pos_upper: [1.0, 1.0, 1.0]
  - name: spatula
    shape: box
    size: [0.1, 0.02, 0.1]
    motion: rigid
    init_pos: [0.65, 0.02, 0.5]
    friction: 50.0
    action: {names: [x, y, z, rx, ry, rz], scale: [0.01, 0.01, 0.0, 0.0, 0.0, 0.05]}
    collides_with: [board]
  - name: board
    shape: box
    size: [0.2, 0.07, 0.28]
    motion: static
    init_pos: [0.3, 0.05, 0.5]
    friction: 5.0
skills:
  - {name: spatula, tools: [spatula], contact: [spatula]}   # original put the contact term on the pin (VERIFY bug)
  - {name: rolling_pin, tools: [rolling_pin], contact: [rolling_pin]}
  - {name: all, tools: [spatula, rolling_pin], contact: [spatula, rolling_pin]}
camera: {center: [0.55, 0.07, 0.5], phi: -0.5, theta: 0.0, radius: 0.75, fov_deg: 60.0}   # single_stage ymls
loss: {sinkhorn_p: 1, sinkhorn_blur: 0.001, subsample: 500, contact_weight: 0.001, velocity_weight: 0.02}
# Seeded (initial state, goal) generator (diffskill_ros/tasks/generators.py). Every key is
# required; unknown keys are rejected. Differences from the original liftspread_generator.py:
#  - radii, positions and sizes are drawn uniformly over the original's linspace ranges (not on its
#    10-point grids), so fixed train/val/test splits never share a configuration;
#  - dough rests `clearance` above the surface under it (board top, or the floor/spatula top,
#    whichever is higher) instead of overlapping the board/spatula by 1-2 cm and being pushed out
#    by the first simulation steps;
#  - one configuration = one (init, goal) pair drawn from `pairs` for its split.
generator:
  kind: liftspread                 # the LiftSpread generator restricted to one stage
  version: "2"                     # 2: mirrored sampling, the same draws as version 1 (lift_spread.yaml)
  clearance: 0.002                 # m between the dough and the surface it rests on
  sampling: mirrored               # original: uniform; jittered, mirrored across the z mid-plane (lift_spread.yaml)
  particles_by_profile: {}         # explicit counts per profile name; otherwise particle density
  splits: {train: 1000, val: 100, test: 50}
  pairs:                           # (init kind, goal kind), one drawn uniformly per configuration
    train: [[spatula_sphere, board_sphere]]
    val: [[spatula_sphere, board_sphere]]
    test: [[spatula_sphere, board_sphere]]
  same_radius: true                # ours: the goal is the init sphere (the 1116_Lift generator is not public)
  sphere_radius: [0.04, 0.07]      # m
  board_sphere_x: [0.32, 0.38]     # m, sphere centre x on the board (z = board centre z)
  board_sphere_init_x: [0.32, 0.38]  # m, the same for board_sphere inits (LiftSpread widens it)
  flat_width: [0.26, 0.30]         # m, x extent of the flat target
  flat_thickness: [0.025, 0.04]    # m, y extent
  flat_depth: 0.16                 # m, z extent
  flat_x: [0.25, 0.35]             # m, centre x
  roller_x_shift: [-0.08, 0.02]    # m, added to the pin's init x
  roller_height: [0.04, 0.14]      # m, pin y = board top + clearance + max(init 2r, goal height) + this;
                                   # original: 2 r_init + 0.1 + this (and min_y 0.19 for flat targets)
