"""The networked runtime: the processes of a run and what each is made of.

One module per concern:

- the agent: ``agent_process`` (its plan, ``agent_main(plan)``), ``agent_exec`` (the lean second
  stage that runs the plan), ``agent`` (the loop of one agent's steps), ``clock`` (lockstep,
  realtime), ``sensor``, ``telemetry`` (what it reports); several agents in one process:
  ``pool`` (their loop) and ``pool_core`` (their step, computed together);
- the monitor: ``monitor_service`` (the ``Monitor``: replay, subscribe, loop, drain, write),
  ``monitor_wire`` (telemetry in, receipts and cache re-asks out), ``monitor`` (the trace
  assembler), ``journal``;
- ``router``: a Zenoh router in Python;
- ``launcher`` (``dat-runtime run``), with ``children`` (its child processes), ``supervision``
  (restarts, the faults summary), ``fault_plan`` (a plan's faults carried out) and ``relay``
  (the link a ``cut-agent`` fault stalls);
- shared by all of them: ``protocol`` (the launcher's READY / GO / RESULT lines, both sides),
  ``session`` (where a Zenoh session listens and connects, opening it), ``signals`` (how a process
  stops), ``health`` (heartbeat files).

An agent process imports only its own part and the shared modules: nothing of the monitor, the
results, the dashboard or the configuration code.
"""
