"""planner_node: plans tool sequences and latent subgoals (``python -m planner_node``)."""
