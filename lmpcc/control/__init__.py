"""lmpcc.control."""
