"""The paper's experiment (section 6 of Lin & Chen) and the communication-step study.

* :mod:`cosim.experiments.runner` -- the paper's system description with freshly built
  FMUs, and running a list of cases through the master (optionally in 2 processes);
* :mod:`cosim.experiments.metrics` -- the per-joint numbers of the summary, from result arrays;
* :mod:`cosim.experiments.paper` -- ``rnfc-cosim paper``: the rho cases and the ablation;
* :mod:`cosim.experiments.step_study` -- ``rnfc-cosim step-study``;
* :mod:`cosim.experiments.figures` -- the PNG figures (matplotlib, Agg);
* :mod:`cosim.experiments.manifest` -- a study's manifest marked failed when an error stops it;
* :mod:`cosim.experiments.summary` -- summary.md / summary.csv and the claims of section 6.
"""
