"""nops_planner package."""
