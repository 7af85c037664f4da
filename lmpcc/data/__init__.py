"""lmpcc.data."""
