"""reach_stack package."""
