"""Container settings: DAT_* environment, the Zenoh config file, the agent id from a pod's name."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from dat_runtime import settings
from dat_runtime.errors import ConfigError
from dat_runtime.runtime.session import Network
from dat_runtime.settings import AgentSettings, MonitorSettings, RouterSettings

from .helpers import cli, environment, require


@pytest.fixture(autouse=True)
def clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """Each test starts with no DAT_* variable and no ZENOH_CONFIG."""
    for name in list(os.environ):
        if settings.is_settings_variable(name):
            monkeypatch.delenv(name)


# -- precedence: command line > environment > Zenoh config file > default -----------------------


def test_every_option_reads_its_variable(monkeypatch: pytest.MonkeyPatch) -> None:
    env = {
        "DAT_CONFIG": "/etc/dat/run.toml",
        "DAT_ID": "3",
        "DAT_CONNECT": "tcp/10.0.0.5:7447, tcp/10.0.0.6:7447",
        "DAT_LISTEN": '["tcp/0.0.0.0:7448"]',
        "ZENOH_CONFIG": "/etc/dat/zenoh.json5",
        "DAT_ZENOH_MODE": "client",
        "DAT_SET": "run.steps=200\nruntime.lease_ms=1000",
        "DAT_ALLOW_INADMISSIBLE": "true",
        "DAT_EXPECT_MONITOR": "yes",
        "DAT_HEARTBEAT": "/tmp/hb.json",
        "DAT_HEARTBEAT_S": "0.5",
        "DAT_OUT": "/results",
        "DAT_ALL_STAGES": "1",
        "DAT_OVERWRITE": "on",
        "DAT_IDLE_TIMEOUT": "12.5",
        "DAT_RERUN": "serve 0.0.0.0:9090",
    }
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    a = settings.load(AgentSettings, {})
    assert a.config == Path("/etc/dat/run.toml") and a.agent_id() == 3
    assert a.connect == ("tcp/10.0.0.5:7447", "tcp/10.0.0.6:7447")
    assert a.listen == ("tcp/0.0.0.0:7448",)
    assert a.zenoh_config == Path("/etc/dat/zenoh.json5") and a.zenoh_mode == "client"
    assert a.sets == ("run.steps=200", "runtime.lease_ms=1000")
    assert a.allow_inadmissible and a.expect_monitor
    assert a.heartbeat == Path("/tmp/hb.json") and a.heartbeat_s == 0.5
    m = settings.load(MonitorSettings, {})
    assert m.out == Path("/results") and m.all_stages and m.overwrite
    assert m.idle_timeout == 12.5 and m.rerun == "serve 0.0.0.0:9090"
    r = settings.load(RouterSettings, {})
    assert r.listen == ("tcp/0.0.0.0:7448",) and r.heartbeat == Path("/tmp/hb.json")
    # DAT_ZENOH_CONFIG is the same as ZENOH_CONFIG
    monkeypatch.delenv("ZENOH_CONFIG")
    monkeypatch.setenv("DAT_ZENOH_CONFIG", "/other.json5")
    assert settings.load(RouterSettings, {}).zenoh_config == Path("/other.json5")


def test_command_line_beats_environment_beats_default(monkeypatch: pytest.MonkeyPatch) -> None:
    assert settings.load(MonitorSettings, {}).idle_timeout == 30.0  # the default
    monkeypatch.setenv("DAT_IDLE_TIMEOUT", "5")
    monkeypatch.setenv("DAT_CONNECT", "tcp/10.0.0.5:7447,tcp/10.0.0.6:7447")
    monkeypatch.setenv("DAT_SET", "run.steps=200\nrun.seed=3")
    assert settings.load(MonitorSettings, {}).idle_timeout == 5.0
    given = {"idle_timeout": 7.0, "connect": ["tcp/1.2.3.4:1"], "sets": ["run.seed=9"]}
    m = settings.load(MonitorSettings, given)
    assert m.idle_timeout == 7.0
    # a list on the command line replaces the environment's list whole
    assert m.connect == ("tcp/1.2.3.4:1",) and m.sets == ("run.seed=9",)


def _zenoh_file(tmp_path: Path) -> Path:
    f = tmp_path / "zenoh.json5"
    f.write_text(
        '{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7009"] },'
        ' listen: { endpoints: ["tcp/127.0.0.1:7010"] },'
        " scouting: { multicast: { enabled: true } } }"
    )
    return f


def _net(s: AgentSettings) -> dict:
    config = Network(
        mode=s.zenoh_mode,
        listen=s.listen,
        connect=s.connect,
        config_file=str(s.zenoh_config) if s.zenoh_config else None,
    ).zenoh_config()
    keys = ("mode", "connect/endpoints", "listen/endpoints", "scouting/multicast/enabled")
    return {k: json.loads(config.get_json(k)) for k in keys}


def test_zenoh_file_fills_in_what_neither_flag_nor_variable_gives(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    assert _net(settings.load(AgentSettings, {}))["mode"] == "peer"  # no file: the default
    monkeypatch.setenv("ZENOH_CONFIG", str(_zenoh_file(tmp_path)))
    from_file = _net(settings.load(AgentSettings, {}))
    assert from_file == {
        "mode": "client",
        "connect/endpoints": ["tcp/127.0.0.1:7009"],
        "listen/endpoints": ["tcp/127.0.0.1:7010"],
        "scouting/multicast/enabled": True,  # the file's choice is kept
    }
    monkeypatch.setenv("DAT_ZENOH_MODE", "peer")
    monkeypatch.setenv("DAT_CONNECT", "tcp/127.0.0.1:7011")
    env = _net(settings.load(AgentSettings, {}))
    assert env["mode"] == "peer" and env["connect/endpoints"] == ["tcp/127.0.0.1:7011"]
    assert env["listen/endpoints"] == ["tcp/127.0.0.1:7010"]  # not overridden: the file's
    flag = _net(settings.load(AgentSettings, {"connect": ["tcp/127.0.0.1:7012"]}))
    assert flag["connect/endpoints"] == ["tcp/127.0.0.1:7012"]


@pytest.mark.parametrize(
    ("name", "value", "message"),
    [
        ("DAT_ID", "abc", "DAT_ID 'abc': expected an agent index (0, 1, ...) or 'hostname'"),
        ("DAT_ID", "-1", "DAT_ID '-1': expected an agent index"),
        ("DAT_EXPECT_MONITOR", "maybe", "DAT_EXPECT_MONITOR 'maybe': Input should be a valid"),
        ("DAT_HEARTBEAT_S", "0", "DAT_HEARTBEAT_S '0': Input should be greater than 0"),
        ("DAT_ZENOH_MODE", "router", "DAT_ZENOH_MODE 'router': expected peer or client"),
        ("DAT_CONNECT", "[1,", "DAT_CONNECT '[1,': not a JSON list"),
    ],
)
def test_bad_variables_are_named(
    monkeypatch: pytest.MonkeyPatch, name: str, value: str, message: str
) -> None:
    monkeypatch.setenv(name, value)
    with pytest.raises(ConfigError) as err:
        settings.load(AgentSettings, {})
    assert str(err.value).startswith(message)


def test_a_bad_flag_is_named_as_the_flag() -> None:
    with pytest.raises(ConfigError, match=r"^--id 'x': expected an agent index"):
        settings.load(AgentSettings, {"id": "x"})


def test_bad_environment_is_one_line_and_exit_2() -> None:
    res = cli("agent", env={"DAT_ID": "abc"})
    assert res.returncode == 2
    assert res.stderr == "error: DAT_ID 'abc': expected an agent index (0, 1, ...) or 'hostname'\n"
    res = cli("monitor", env={"DAT_IDLE_TIMEOUT": "nan", "DAT_OUT": "/nonexistent-never-made"})
    assert res.returncode == 2 and res.stderr.startswith("error: DAT_IDLE_TIMEOUT 'nan': ")
    assert res.stderr.count("\n") == 1 and not Path("/nonexistent-never-made").exists()
    res = cli("agent", env={})
    assert res.returncode == 2 and res.stderr.startswith("error: agent id: give --id or DAT_ID")
    # the command line wins: --id 9 is used, the bad DAT_ID is never read
    res = cli("agent", "--id", "9", env={"DAT_ID": "abc"})
    assert res.returncode == 2 and res.stderr == "error: --id 9: the graph has agents 0..3\n"
    # a DAT_SET override reaches the config like --set does
    res = cli("agent", env={"DAT_ID": "0", "DAT_SET": "run.steps=0"})
    assert res.returncode == 2 and res.stderr.startswith("error: run.steps: ")


# -- the agent id from a StatefulSet pod's host name --------------------------------------------


@pytest.mark.parametrize(
    ("hostname", "ordinal"),
    [("agents-0", 0), ("agents-3", 3), ("dat-agent-12", 12), ("a-b-7\n", 7)],
)
def test_ordinal_of_a_statefulset_pod(hostname: str, ordinal: int) -> None:
    assert settings.ordinal_of(hostname) == ordinal


@pytest.mark.parametrize("hostname", ["agents", "agents-", "agents-3a", "3", "4f2a9c1e0b7d"])
def test_host_names_without_an_ordinal_are_refused(hostname: str) -> None:
    with pytest.raises(ConfigError, match="does not end in -<ordinal>"):
        settings.ordinal_of(hostname)


def test_dat_id_hostname_uses_the_pods_ordinal() -> None:
    """In a UTS namespace named like a StatefulSet pod, DAT_ID=hostname takes the ordinal."""
    require(
        os.geteuid() == 0 and shutil.which("unshare") is not None,
        "root and unshare(1), for a host name of its own",
    )

    def agent_as(hostname: str) -> subprocess.CompletedProcess[str]:
        script = 'hostname "$0" && exec "$1" -m dat_runtime agent'
        return subprocess.run(
            ["unshare", "--uts", "sh", "-c", script, hostname, sys.executable],
            capture_output=True,
            text=True,
            timeout=60,
            env=environment({"DAT_ID": "hostname"}),
        )

    # the paper example has agents 0..3: the ordinal 7 reached the range check
    res = agent_as("agents-7")
    assert res.returncode == 2 and res.stderr == "error: --id 7: the graph has agents 0..3\n"
    res = agent_as("agents")
    assert res.returncode == 2
    assert res.stderr == (
        "error: host name 'agents' does not end in -<ordinal> (as a StatefulSet pod's does)\n"
    )


def test_run_does_not_hand_its_environment_on(tmp_path: Path) -> None:
    """`run` starts its processes with its own settings: a DAT_ID or DAT_HEARTBEAT in its
    environment would otherwise make every agent the same agent or share one file."""
    hb = tmp_path / "hb.json"
    res = cli(
        "run",
        "--steps",
        "30",
        "--out",
        str(tmp_path / "out"),
        env={"DAT_ID": "2", "DAT_HEARTBEAT": str(hb), "DAT_SET": "run.steps=0"},
    )
    assert res.returncode == 0, res.stderr
    assert not hb.exists()
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["network"]["missing_telemetry"] == 0
