"""DiffSkill-ROS core library: differentiable dough simulator, losses, skills, planner.

This package never imports ROS; the node packages (sim_node, policy_node, planner_node) and
msgs_adapters wrap it.
"""

__version__ = "0.1.0"
