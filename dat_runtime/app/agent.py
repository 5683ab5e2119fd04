"""``dat-runtime agent``: the plain values an agent process reads off a validated configuration.

The agent process itself loads no configuration code (pydantic), so the command reads what it
needs here, on the command's side, and hands the lean process an :class:`AgentSpec`.
"""

from __future__ import annotations

from dat_runtime import config
from dat_runtime.runtime.agent_process import AgentSpec

__all__ = ["agent_spec"]


def agent_spec(cfg: config.Config) -> AgentSpec:
    """The :class:`AgentSpec` of a validated configuration."""
    rt = cfg.runtime
    return AgentSpec(
        run=rt.run,
        steps=cfg.run.steps,
        seed=cfg.run.seed,
        clock=rt.clock,
        period_ms=rt.period_ms,
        collect_fraction=rt.collect_fraction,
        start_at=rt.start_at,
        timeout_s=rt.timeout_s,
        restart_wait_s=rt.restart_wait_s or 0.0,
        ready_timeout_s=rt.ready_timeout_s,
        sensor=rt.sensor,
        latency=cfg.network.latency,
        burst=None if cfg.network.burst is None else cfg.network.burst.model_dump(),
        lease_ms=rt.lease_ms,
        telemetry_every=config.telemetry_batch(cfg),
        telemetry_cache=config.telemetry_cache_batches(cfg),
        monitor_outage_s=rt.monitor_outage_s,
        kalman=rt.kalman,
        journal_dir=rt.journal_dir or None,
    )
