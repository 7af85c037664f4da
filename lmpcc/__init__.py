"""lmpcc: learning-based Model Predictive Contouring Control for vehicle evasive manoeuvres.

Subpackages (imported on demand, so ``import lmpcc`` stays light):

- :mod:`lmpcc.vehicle`   parameters, tyres, the single-track prediction model of paper eq. (1)
- :mod:`lmpcc.sim`       simulated plants (double-track, commonroad multi-body) and sensors
- :mod:`lmpcc.scenarios` ISO 3888-2 double lane change, collision-avoidance variant, model-check manoeuvres
- :mod:`lmpcc.models`    GP / Student-t Laplace / sparse / Student-t process models, training, posteriors
- :mod:`lmpcc.control`   reference path, MPCC, solvers, closed loop
- :mod:`lmpcc.data`      logs, mismatch targets and data sets
- :mod:`lmpcc.learn`     the learned-model door: train a mismatch model on logs, hold it, score it
- :mod:`lmpcc.simulation` closed-loop runs from a spec: plant and controller factories, the run folder
- :mod:`lmpcc.study`     studies: the spec-hash cache, the runner, cached stages, sweeps, the paper's study
- :mod:`lmpcc.commands`  one module per ``lmpcc`` command (:mod:`lmpcc.cli` registers them)
"""

__version__ = "0.1.0"
