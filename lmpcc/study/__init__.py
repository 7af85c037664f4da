"""Studies of many runs: the spec-hash cache, the runner, cached stages, sweeps and the paper's study.

- :mod:`lmpcc.study.cache`: run folders keyed by a hash of the run's spec;
- :mod:`lmpcc.study.runner`: many specs in this process, local Dask workers or a Dask cluster;
  :mod:`lmpcc.study.tasks` the tasks it runs (a closed-loop run whose files travel back);
- :mod:`lmpcc.study.stages`: a study as a graph of cached stages;
- :mod:`lmpcc.study.sweep`: the highest passing speed per controller (:func:`~lmpcc.study.sweep.run_sweep`);
- :mod:`lmpcc.study.collect`: the paper's manoeuvres as a data folder of run logs;
- :mod:`lmpcc.study.settings`, :mod:`lmpcc.study.paper_stages`, :mod:`lmpcc.study.reproduce`: the paper's
  study; :mod:`lmpcc.study.report`, :mod:`lmpcc.study.figures` and :mod:`lmpcc.study.outputs` its tables,
  claims and figures;
- :mod:`lmpcc.study.compare_models`: the nominal model against the plants;
- :mod:`lmpcc.study.outlier_study`: GP and STP as the bearings' outliers grow.
"""
