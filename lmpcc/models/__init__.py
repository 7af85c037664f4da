"""lmpcc.models."""
