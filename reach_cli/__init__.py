"""reach_cli: the adaptive-reach command line, experiments and reports."""
