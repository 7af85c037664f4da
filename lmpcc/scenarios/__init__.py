"""lmpcc.scenarios."""
