"""netem package of swarmemu."""
