"""The application layer: what a command does between loading its config and printing.

A command of :mod:`dat_runtime.cli` parses its options, loads the config and makes one call here.
These functions orchestrate the layers below (the simulator, the runtime, the results directory,
the dashboard) and print nothing: status lines, progress and the final summary go to the
:class:`~dat_runtime.app.report.Report` the caller passes in.

- :mod:`~dat_runtime.app.report`: the :class:`Report` protocol and the :class:`Summary` of a run,
  also rebuilt from a results directory's ``summary.json``.
- :mod:`~dat_runtime.app.theory`: the tables of ``dat-runtime theory``.
- :mod:`~dat_runtime.app.simulate`: the Monte Carlo simulation, its results and its dashboard.
- :mod:`~dat_runtime.app.run`: the networked run on one host and its summary.
- :mod:`~dat_runtime.app.monitor`: the monitor's results directory and its journal rule.

Commands whose work is a single library call (``health``, ``security init``, ``plot``) call that
library directly.
"""
