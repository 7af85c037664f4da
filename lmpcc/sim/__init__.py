"""lmpcc.sim."""
