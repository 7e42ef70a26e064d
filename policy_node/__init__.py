"""policy_node: executes the latest plan with the skill policies (``python -m policy_node``)."""
