"""Zenoh key expressions of a run: the one place that builds and parses them (docs/design.md §4).

Layout, for a run named ``<run>`` and agent id ``<i>`` (a non-negative decimal integer)::

    dat/<run>/agent/<i>/predicted     agent i's predictions x̂_i^p(m+τ|m), p = 1..n, one per step
    dat/<run>/agent/<i>/telemetry     agent i's telemetry for the monitor, one per batch of steps
    dat/<run>/agent/<i>/measurement   z_i(m), published by an external sensor for agent i
    dat/<run>/agent/<i>/ack           the monitor's receipt: the newest run of i's steps it holds
    dat/<run>/agent/<i>/latest        queryable: agent i's newest prediction payload (the same
                                      bytes it last put on ``predicted``), for a neighbour that
                                      rejoins or has to resynchronise
    dat/<run>/alive/<i>               liveliness token of agent i (declared once it can receive)
    dat/<run>/monitor/alive           liveliness token of the monitor (declared once it subscribes)

A run name is one non-empty key chunk: it must not contain ``/`` or any of the Zenoh wildcard and
verbatim characters ``* $ # ?``, nor whitespace or control characters.
"""

from __future__ import annotations

from dat_runtime.errors import CodecError, ConfigError

__all__ = [
    "ROOT",
    "validate_run",
    "predicted",
    "telemetry",
    "telemetry_cache",
    "measurement",
    "ack",
    "latest",
    "alive",
    "monitor_alive",
    "all_predicted",
    "all_telemetry",
    "all_measurements",
    "all_alive",
    "agent_of",
]

ROOT = "dat"
_FORBIDDEN = set("*$/#?")
_TOPICS = ("predicted", "telemetry", "measurement", "ack", "latest")


def validate_run(run: str) -> str:
    """Return ``run`` if it is a valid run name, else raise ConfigError."""
    if not isinstance(run, str) or not run:
        raise ConfigError("run name must be a non-empty string")
    bad = sorted({c for c in run if c in _FORBIDDEN or c.isspace() or not c.isprintable()})
    if bad:
        raise ConfigError(f"run name {run!r} contains forbidden characters {''.join(bad)!r}")
    return run


def _agent(agent: int) -> int:
    if isinstance(agent, bool) or not isinstance(agent, int) or not 0 <= agent < 2**32:
        raise ConfigError(f"agent id must be an integer in [0, 2**32), got {agent!r}")
    return agent


def _agent_key(run: str, agent: int, topic: str) -> str:
    return f"{ROOT}/{validate_run(run)}/agent/{_agent(agent)}/{topic}"


def predicted(run: str, agent: int) -> str:
    """Key agent ``agent`` publishes its predictions on."""
    return _agent_key(run, agent, "predicted")


def telemetry(run: str, agent: int) -> str:
    """Key agent ``agent`` publishes telemetry on."""
    return _agent_key(run, agent, "telemetry")


def telemetry_cache(run: str, agent: int) -> str:
    """Key expression of agent ``agent``'s telemetry cache: the queryable its zenoh-ext advanced
    publisher declares under ``<telemetry key>/@adv/``; a ``get`` on it (replies accepted on any
    key) is answered with the cached batches, each on the telemetry key."""
    return f"{telemetry(run, agent)}/@adv/**"


def measurement(run: str, agent: int) -> str:
    """Key an external sensor publishes z_i(m) on for agent ``agent``."""
    return _agent_key(run, agent, "measurement")


def ack(run: str, agent: int) -> str:
    """Key the monitor acknowledges agent ``agent``'s telemetry on."""
    return _agent_key(run, agent, "ack")


def monitor_alive(run: str) -> str:
    """Liveliness token key of the monitor (not matched by :func:`all_alive`)."""
    return f"{ROOT}/{validate_run(run)}/monitor/alive"


def latest(run: str, agent: int) -> str:
    """Key of agent ``agent``'s queryable that answers with its newest prediction payload."""
    return _agent_key(run, agent, "latest")


def alive(run: str, agent: int) -> str:
    """Liveliness token key of agent ``agent``."""
    return f"{ROOT}/{validate_run(run)}/alive/{_agent(agent)}"


def all_predicted(run: str) -> str:
    """Key expression matching every agent's predictions."""
    return f"{ROOT}/{validate_run(run)}/agent/*/predicted"


def all_telemetry(run: str) -> str:
    """Key expression matching every agent's telemetry (what the monitor subscribes to)."""
    return f"{ROOT}/{validate_run(run)}/agent/*/telemetry"


def all_measurements(run: str) -> str:
    """Key expression matching every agent's measurement key."""
    return f"{ROOT}/{validate_run(run)}/agent/*/measurement"


def all_alive(run: str) -> str:
    """Key expression matching every agent's liveliness token."""
    return f"{ROOT}/{validate_run(run)}/alive/*"


def _parse_id(text: str, key: str) -> int:
    # digits only: no sign, no spaces, no leading zeros (one spelling per id)
    if not text.isdigit() or not text.isascii() or (len(text) > 1 and text[0] == "0"):
        raise CodecError(f"key {key!r}: agent id {text!r} is not a canonical decimal integer")
    value = int(text)
    if value >= 2**32:
        raise CodecError(f"key {key!r}: agent id {value} does not fit in u32")
    return value


def agent_of(key: str, run: str | None = None) -> int:
    """Agent id in a key built by this module; with ``run``, also check the key is of that run.

    Raises CodecError for any key this module would not have built.
    """
    parts = str(key).split("/")
    if len(parts) == 5 and parts[0] == ROOT and parts[2] == "agent" and parts[4] in _TOPICS:
        agent_text = parts[3]
    elif len(parts) == 4 and parts[0] == ROOT and parts[2] == "alive":
        agent_text = parts[3]
    else:
        raise CodecError(f"key {key!r} is not a dat-runtime agent key")
    if run is not None and parts[1] != run:
        raise CodecError(f"key {key!r} is not of run {run!r}")
    return _parse_id(agent_text, key)
