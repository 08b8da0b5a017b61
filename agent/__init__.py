"""agent package of swarmemu."""
