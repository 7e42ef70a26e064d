# planner_node defaults (python -m planner_node --ros-args --params-file planner_node/params.yaml).
# Every key is a field of planner_node.node.PlannerNodeConfig; planner.* of diffskill_ros.planning.PlannerConfig.
planner_node:
  ros__parameters:
    task: LiftSpread
    models: ""              # "" = models/<task> (bundled)
    plan_on_goal: true
    threads: 1
    sensor_qos: sensor_data
    planner:
      horizon: 0            # 0 = the task's num_stages
      n_seeds: 1000
      iterations: 500
      lr: 0.5
      max_sq_norm: 8.0
      seed: 0
      dtype: auto
      objective: auto       # auto = the models' planner.json (e.g. log for GatherTransport), else product
      reward_scale: -1.0    # -1 = auto: the models' planner.json, else 10
      last_subgoal: auto    # auto = the models' planner.json (e.g. goal_decoded), else decoded
