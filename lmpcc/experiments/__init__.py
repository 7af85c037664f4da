"""lmpcc.experiments."""
