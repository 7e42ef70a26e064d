"""ROS 2 simulator node: a thin adapter that serves :class:`diffskill_ros.sim.env.DoughEnv`.

Run with ``python -m sim_node [--ros-args -p mode:=lockstep --params-file sim_node/params.yaml]``.
Topics, services, frames and QoS follow shared/ros_interfaces.md section A. Topic names are
relative (``camera/camera/color/image_raw``, ...), so ``-r __ns:=/sim2`` moves a whole second
simulator; ``/clock`` and ``/diagnostics`` stay global.
"""
