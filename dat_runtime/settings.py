"""Process settings of ``agent``, ``monitor`` and ``router``: command line, environment, Zenoh file.

Each option of these commands can also come from an environment variable ``DAT_<OPTION>``
(``--expect-monitor`` is ``DAT_EXPECT_MONITOR``, the CONFIG argument ``DAT_CONFIG``, ``--set``
``DAT_SET``); the Zenoh config file from ``ZENOH_CONFIG`` (or ``DAT_ZENOH_CONFIG``).  For every
option the first of these that gives a value wins:

1. the command line;
2. the environment (``DAT_*``, ``ZENOH_CONFIG``);
3. the Zenoh config file, for what it holds: the session mode and the listen and connect endpoints
   (and everything else Zenoh reads from it);
4. the default.

A value given on the command line replaces the environment's whole value (``--connect`` replaces
``DAT_CONNECT``, ``--set`` replaces ``DAT_SET``).  Lists in the environment are JSON lists, or
endpoints separated by commas (``DAT_CONNECT=tcp/10.0.0.5:7447,tcp/10.0.0.6:7447``), or overrides
one per line (``DAT_SET``).  Booleans accept 1/0, true/false, yes/no, on/off.  An empty variable
counts as unset.

The agent id (``--id``, ``DAT_ID``) is a number, or ``hostname``: the ordinal at the end of the
host name, as a Kubernetes StatefulSet names its pods (``agents-3`` is agent 3).  The manifests in
``deploy/k8s`` fill ``DAT_ID`` from the pod's ``apps.kubernetes.io/pod-index`` label instead
(downward API), which needs no parsing.

The launcher's protocol options (``--announce``, ``--wait-go``) are not read from the
environment, and ``dat-runtime run`` does not pass ``DAT_*`` variables (nor ``ZENOH_CONFIG``) on
to the processes it starts.

Bad values raise :class:`ConfigError` naming the flag or the variable they came from.
"""

from __future__ import annotations

import json
import re
import socket
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import AliasChoices, Field, ValidationError, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from dat_runtime.errors import ConfigError

__all__ = [
    "ENV_PREFIX",
    "AgentSettings",
    "MonitorSettings",
    "RouterSettings",
    "load",
    "ordinal_of",
    "is_settings_variable",
]

ENV_PREFIX = "DAT_"
ZENOH_ENV = "ZENOH_CONFIG"
_ORDINAL = re.compile(r"-(\d+)$")


def ordinal_of(hostname: str) -> int:
    """The StatefulSet ordinal at the end of a pod's host name: ``agents-3`` → 3."""
    found = _ORDINAL.search(hostname.strip())
    if found is None:
        raise ConfigError(
            f"host name {hostname!r} does not end in -<ordinal> (as a StatefulSet pod's does)"
        )
    return int(found.group(1))


def is_settings_variable(name: str) -> bool:
    """Whether an environment variable is read by these settings (the launcher drops them)."""
    return name.startswith(ENV_PREFIX) or name == ZENOH_ENV


def _split(value: Any, sep: str) -> Any:
    if not isinstance(value, str):
        return value
    text = value.strip()
    if text.startswith("["):
        try:
            return json.loads(text)
        except json.JSONDecodeError as err:
            raise ValueError(f"not a JSON list: {err}") from None
    return [p.strip() for p in re.split(sep, text) if p.strip()]


class _Common(BaseSettings):
    model_config = SettingsConfigDict(
        env_prefix=ENV_PREFIX,
        frozen=True,
        extra="forbid",
        populate_by_name=True,
        allow_inf_nan=False,
        env_ignore_empty=True,  # DAT_CONFIG= (as compose writes an unset ${VAR}) means unset
    )

    connect: Annotated[tuple[str, ...], NoDecode] = ()
    """Zenoh endpoints to connect to."""
    listen: Annotated[tuple[str, ...], NoDecode] = ()
    """Zenoh endpoints to listen on."""
    zenoh_config: Path | None = Field(
        None, validation_alias=AliasChoices("DAT_ZENOH_CONFIG", ZENOH_ENV)
    )
    """A Zenoh JSON5 config file to start from."""
    heartbeat: Path | None = None
    """Write a heartbeat file here (``dat-runtime health`` checks it)."""
    heartbeat_s: float = Field(1.0, gt=0)
    """Seconds between heartbeat writes."""

    @field_validator("connect", "listen", mode="before")
    @classmethod
    def _endpoints(cls, value: Any) -> Any:
        return _split(value, r"[,\s]+")


class _Process(_Common):
    config: Path | None = None
    """The TOML config (default: the embedded paper example)."""
    sets: Annotated[tuple[str, ...], NoDecode] = Field((), validation_alias=AliasChoices("DAT_SET"))
    """``dotted.key=value`` overrides."""
    allow_inadmissible: bool = False
    zenoh_mode: Literal["peer", "client"] | None = None
    """None: the Zenoh config file's mode, else peer."""

    @field_validator("sets", mode="before")
    @classmethod
    def _overrides(cls, value: Any) -> Any:
        return _split(value, r"\n")

    @field_validator("zenoh_mode", mode="before")
    @classmethod
    def _mode(cls, value: Any) -> Any:
        if value is not None and value not in ("peer", "client"):
            raise ValueError("expected peer or client")
        return value


class AgentSettings(_Process):
    id: int | Literal["hostname"] | None = None
    """This agent's id: a number, or ``hostname`` (the StatefulSet ordinal of the host name)."""
    ids: str | None = None
    """Several agents in this process: ``0-249``, ``0,4,7-9``, or ``hostname:K`` (the StatefulSet
    ordinal p of the host name hosts agents p·K … p·K + K − 1)."""
    expect_monitor: bool = False
    rejoin: bool = False

    @field_validator("id", mode="before")
    @classmethod
    def _id(cls, value: Any) -> Any:
        text = str(value).strip()
        if text == "hostname" or value is None:
            return value and text
        if not text.isdigit():
            raise ValueError("expected an agent index (0, 1, ...) or 'hostname'")
        return int(text)

    def agent_id(self) -> int:
        """The id, with ``hostname`` resolved; ConfigError if none was given."""
        if self.id is None:
            raise ConfigError(
                "agent id: give --id or DAT_ID (a number, or 'hostname' for a StatefulSet pod)"
            )
        if self.id == "hostname":
            return ordinal_of(socket.gethostname())
        return self.id


class MonitorSettings(_Process):
    out: Path | None = None
    all_stages: bool = False
    overwrite: bool = False
    idle_timeout: float = Field(30.0, gt=0)
    rerun: str = "off"
    resume: bool = False


class RouterSettings(_Common):
    pass


def _source(field: str, given: dict[str, Any], settings_cls: type[_Common]) -> str:
    """How the user spelled the field that failed: its flag, or its variable."""
    info = settings_cls.model_fields.get(field)
    if field in given:
        return (
            "CONFIG" if field == "config" else "--" + field.replace("_", "-").replace("sets", "set")
        )
    if info is not None and isinstance(info.validation_alias, AliasChoices):
        names = [str(c) for c in info.validation_alias.choices]
        return " or ".join(names)
    return ENV_PREFIX + field.upper()


def load(settings_cls: type[_Common], given: dict[str, Any]) -> Any:
    """Settings from ``given`` (what the command line set, by field name) over the environment."""
    try:
        return settings_cls(**given)
    except ValidationError as err:
        first = err.errors()[0]
        field = str(first["loc"][0]) if first["loc"] else "settings"
        where = _source(field, given, settings_cls)
        value = first.get("input")
        shown = f" {value!r}" if isinstance(value, str | int | float) else ""
        msg = first["msg"].removeprefix("Value error, ")
        raise ConfigError(f"{where}{shown}: {msg}") from None
