# policy_node defaults (python -m policy_node --ros-args --params-file policy_node/params.yaml).
# Every key is a field of policy_node.node.PolicyNodeConfig; executor.* of diffskill_ros.planning.ExecutorConfig.
policy_node:
  ros__parameters:
    task: LiftSpread
    models: ""              # "" = models/<task> (bundled)
    mode: realtime          # lockstep: drives /sim/step (sim_node mode lockstep)
    control_rate: 20.0
    stale_timeout: 0.5
    lockstep_timeout: 60.0  # lockstep: stop when a step's observation takes longer, s
    service_timeout: 5.0    # realtime: call /sim/reset_tools again when its answer takes longer, s
    service_retries: 1      # realtime: repeated reset calls before stopping with an ERROR
    auto_execute: false     # true: execute every new /plan without /policy/start
    autostart: true         # configure + activate at start-up
    sensor_qos: sensor_data
    threads: 1
    max_skills: 3
    executor:
      max_steps: 50
      zero_steps: 10
      done_threshold: 0.5
      last_max_steps: 0     # the last skill's step budget; 0 = max_steps
      stop_ratio: 0.0       # plan monitor: > 0 ends the plan when stopping scores > ratio x the rest (needs /goal images)
      repeat_last: -1       # more passes of the last skill; -1 = the models' planner.json, else 0
