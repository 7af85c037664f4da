"""lmpcc.data: run-log schema and Parquet I/O (:mod:`lmpcc.data.log`), mismatch targets and data sets."""
