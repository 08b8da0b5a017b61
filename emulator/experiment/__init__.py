"""`swarmemu experiment`: grids of conditions x seeds, run as full swarms, summarised.

- :mod:`.spec`: the experiment TOML -> frozen :class:`~.spec.Experiment` (cells x seeds),
  every override validated against the scenario schema (pure).
- :mod:`.stats`: median, IQR, seeded bootstrap CI of the median (pure).
- :mod:`.tables`: metric registry, results rows, results.csv, summary.md/json.
- :mod:`.executors`: one run as a ``swarmemu run`` subprocess; local and Dask executors.
- :mod:`.runner`: the command: output folder, resume, progress bar, header, outputs.
- :mod:`.plots`: metric vs grid key (median + IQR band), heatmaps.
"""
