"""dashboard package of swarmemu."""
