"""sim_mjx."""
