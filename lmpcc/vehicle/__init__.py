"""lmpcc.vehicle."""
