# policy_node defaults (python -m policy_node --ros-args --params-file policy_node/params.yaml).
# Every key is a field of policy_node.node.PolicyNodeConfig; executor.* of diffskill_ros.planning.ExecutorConfig.
policy_node:
  ros__parameters:
    task: LiftSpread
    models: ""              # "" = models/<task> (bundled)
    mode: realtime          # lockstep: drives /sim/step (sim_node mode lockstep)
    control_rate: 20.0
    stale_timeout: 0.5
    auto_execute: false     # true: execute every new /plan without /policy/start
    autostart: true         # configure + activate at start-up
    sensor_qos: sensor_data
    threads: 1
    max_skills: 3
    executor:
      max_steps: 50
      zero_steps: 10
      done_threshold: 0.5
