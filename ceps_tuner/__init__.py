"""ceps_tuner package."""
