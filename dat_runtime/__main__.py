"""python -m dat_runtime: the same command line as dat-runtime.

With ``_DAT_AGENT_PLAN`` in the environment this is the second stage of ``dat-runtime agent``
(:mod:`dat_runtime.runtime.agent_exec`): the agent alone, without the command-line and
configuration code, which this module then never imports.
"""

import os

if "_DAT_AGENT_PLAN" in os.environ:
    from dat_runtime.runtime.agent_exec import second_stage

    second_stage()
else:
    from dat_runtime.cli import main

    main()
