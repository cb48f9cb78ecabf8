"""xcsf_policy package."""
