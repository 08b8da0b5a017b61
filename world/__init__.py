"""world package of swarmemu."""
