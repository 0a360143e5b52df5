"""agent_node package."""
