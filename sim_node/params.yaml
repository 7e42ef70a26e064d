# sim_node defaults (python -m sim_node --ros-args --params-file sim_node/params.yaml).
# Every key is a field of sim_node.params.SimNodeConfig (see its docstring).
sim_node:
  ros__parameters:
    task: LiftSpread
    profile: cpu
    split: train
    config_index: 0
    seed: 0
    mode: realtime
    control_rate: 20.0
    image_width: 64
    image_height: 64
    depth_encoding: 32FC1
    world_frame: world
    camera_frame: camera_color_optical_frame
    command_timeout: 0.1
