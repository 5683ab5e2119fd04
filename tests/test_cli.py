"""Every CLI command, run as a subprocess, and the results-directory contract."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dat_runtime.core import theory
from dat_runtime.core.network import run_network

from .conftest import paper
from .helpers import cli, trace


def test_version_and_help() -> None:
    out = cli("--version")
    assert out.returncode == 0 and out.stdout.startswith("dat-runtime ")
    out = cli("--help")
    assert out.returncode == 0 and "simulate" in out.stdout and "theory" in out.stdout


def test_theory_prints_the_paper_numbers() -> None:
    out = cli("theory", "--stages", "1,10,100")
    assert out.returncode == 0, out.stderr
    assert "0.292893" in out.stdout  # λ2(L̄)
    assert "0.931773" in out.stdout  # α/β
    assert "0.00255924" in out.stdout  # bound for n = 100: 0.931773^100 · 3


def test_simulate_writes_the_results_contract(tmp_path: Path) -> None:
    out_dir = tmp_path / "res"
    out = cli(
        "simulate",
        "--trials",
        "3",
        "--steps",
        "60",
        "--seed",
        "9",
        "--stages",
        "4",
        "--all-stages",
        "--out",
        str(out_dir),
    )
    assert out.returncode == 0, out.stderr
    assert "lem4 prediction" in out.stdout
    summary = json.loads((out_dir / "summary.json").read_text())
    assert summary["edges"] == [[0, 1], [1, 2], [2, 3]]
    assert summary["drop_prob"] == [0.5, 0.5, 0.5]
    assert summary["tau"] == 5 and summary["stages"] == 4
    assert summary["gains"] == {"epsilon": 0.125, "alpha": 0.5, "k_x": 0.5, "k_r": 0.5}
    assert summary["reference_limit"] == pytest.approx([2.0, 1.0, 5.0, 2.0])
    assert summary["config"]["algorithm"]["stages"] == 4 and summary["config"]["run"]["seed"] == 9
    assert summary["theory"]["lambda2"] == pytest.approx(1 - np.cos(np.pi / 4))
    params = paper("algorithm.stages=4")
    assert summary["theory"]["lemma4_last_stage"] == pytest.approx(
        theory.lemma4(params)[-1].tolist()
    )
    assert set(summary["final"]) >= {"error_of_mean", "error_of_mean_se", "bound", "lemma4_error"}
    # theor:conv's bound (α/β)^n ‖r̃*‖ in closed form: β = α + ε λ2(L̄), λ2 = 1 − cos(π/4), and
    # r̃* = r* − 2.5 = (−0.5, −1.5, 2.5, −0.5), of norm 3
    beta = 0.5 + 0.125 * (1 - np.cos(np.pi / 4))
    bound = (0.5 / beta) ** 4 * 3.0
    assert summary["theory"]["bound"] == pytest.approx(bound, rel=1e-12)
    assert summary["final"]["bound"] == pytest.approx(bound, rel=1e-12)
    # lem4's x^{n,*} = (α A⁻¹)^n r*, A = α I + ε L̄ with L̄ = L_path / 2: its distance from r̄* 1
    lap = np.diag([1.0, 2.0, 2.0, 1.0]) - np.diag([1.0] * 3, 1) - np.diag([1.0] * 3, -1)
    step = 0.5 * np.linalg.inv(0.5 * np.eye(4) + 0.125 * lap / 2)
    x_star = np.linalg.matrix_power(step, 4) @ np.array([2.0, 1.0, 5.0, 2.0])
    lemma4_error = np.linalg.norm(x_star - 2.5)
    assert summary["theory"]["lemma4_last_stage"] == pytest.approx(x_star.tolist(), rel=1e-12)
    assert summary["final"]["lemma4_error"] == pytest.approx(lemma4_error, rel=1e-12)

    t = trace(out_dir)
    assert list(t) == [
        "trial",
        "step",
        "agent",
        "x",
        "r",
        "r_hat",
        "x_1",
        "x_2",
        "x_3",
        "x_4",
    ]
    assert len(t["x"]) == 3 * 60 * 4
    assert np.array_equal(t["trial"][:5], [0, 0, 0, 0, 0]) and np.array_equal(
        t["agent"][:5], [0, 1, 2, 3, 0]
    )
    np.testing.assert_array_equal(t["x"], t["x_4"])
    # trial 0 of the file is the per-agent run with the same seed
    ref = run_network(params, 60, seed=9)
    first = t["trial"] == 0
    np.testing.assert_allclose(t["x"][first].reshape(60, 4), ref.x, atol=1e-9)
    np.testing.assert_allclose(t["r"][first].reshape(60, 4), ref.r, atol=1e-12)


def test_simulate_refuses_to_overwrite_results(tmp_path: Path) -> None:
    assert cli("simulate", "--trials", "1", "--steps", "5", "--out", str(tmp_path)).returncode == 0
    out = cli("simulate", "--trials", "1", "--steps", "5", "--out", str(tmp_path))
    assert out.returncode == 2 and "already holds results" in out.stderr
    assert (
        cli(
            "simulate", "--trials", "1", "--steps", "5", "--out", str(tmp_path), "--overwrite"
        ).returncode
        == 0
    )


def test_simulate_modes_and_default_out_dir(tmp_path: Path) -> None:
    out = cli("simulate", "--trials", "2", "--steps", "30", "--mode", "naive", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    (run_dir,) = (tmp_path / "results").iterdir()
    assert json.loads((run_dir / "summary.json").read_text())["mode"] == "naive"


def test_simulate_engines_write_the_same_trace(tmp_path: Path) -> None:
    traces = {}
    for engine in ("numba", "numpy"):
        out = cli("simulate", "--trials", "2", "--steps", "40", "--engine", engine,
                  "--out", str(tmp_path / engine))  # fmt: skip
        assert out.returncode == 0, out.stderr
        summary = json.loads((tmp_path / engine / "summary.json").read_text())
        assert summary["config"]["simulate"]["engine"] == engine
        traces[engine] = trace(tmp_path / engine)
    for column in ("x", "r", "r_hat"):
        a, b = (t[column] for t in traces.values())
        assert a.shape == (2 * 40 * 4,) and np.abs(a - b).max() <= 1e-12


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["simulate", "--set", "network.drop_prob=1.5"],
            "error: network.drop_prob: Input should be less than 1",
        ),
        (
            ["simulate", "--set", "algorithm.epsilon=0.7"],
            "error: algorithm.epsilon = 0.7 is outside",
        ),
        (["simulate", "--mode", "turbo"], "error: simulate.mode: Input should be"),
        (["simulate", "--engine", "gpu"], "error: simulate.engine: Input should be"),
        (["simulate", "/nonexistent.toml"], "error: /nonexistent.toml: no such file"),
        (
            ["theory", "--set", "graph.agents=1"],
            "error: graph.agents: Input should be greater than or equal to 2",
        ),
        (["theory", "--stages", "a,b"], "error: --stages 'a,b': expected comma-separated integers"),
        (
            ["simulate", "--steps", "3", "--out", "/proc/no/such"],
            "error: --out /proc/no/such: cannot",
        ),
        (["run", "--restart", "always"], "error: --restart 'always': expected one of never, "),
        (["run", "--max-restarts", "-1"], "error: --max-restarts -1: must be >= 0"),
    ],
)
def test_bad_input_exits_2_with_one_line_and_no_traceback(args: list[str], message: str) -> None:
    out = cli(*args)
    assert out.returncode == 2
    assert out.stderr.strip().startswith(message), out.stderr
    assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1


def test_inadmissible_gains_run_with_the_flag(tmp_path: Path) -> None:
    out = cli(
        "simulate",
        "--set",
        "algorithm.epsilon=0.7",
        "--allow-inadmissible",
        "--trials",
        "1",
        "--steps",
        "10",
        "--out",
        str(tmp_path / "r"),
    )
    assert out.returncode == 0, out.stderr
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["gains"]["epsilon"] == 0.7
    # the run used that gain: its trace is the per-agent run with ε = 0.7
    ref = run_network(paper("algorithm.epsilon=0.7", allow_inadmissible=True), 10, seed=0)
    np.testing.assert_allclose(trace(tmp_path / "r", 10)["x"], ref.x, atol=1e-9, rtol=0)


def test_unknown_option_is_a_usage_error() -> None:
    out = cli("simulate", "--trails", "3")
    assert out.returncode == 2 and "No such option" in out.stderr


@pytest.mark.parametrize(
    "form",
    [
        ["--rerun", "save", "{}"],  # two words, as typed without quotes
        ["--rerun", "save {}"],  # one quoted value
        ["--rerun=save", "{}"],
    ],
)
def test_rerun_save_as_two_words_or_one_writes_the_dashboard(tmp_path: Path, form: list[str]):
    from dat_runtime.dashboard.sink import read_scalars

    rrd = tmp_path / "dash.rrd"
    args = [a.format(rrd) for a in form]
    out = cli("simulate", "--trials", "2", "--steps", "30", *args, "--out", str(tmp_path / "r"))
    assert out.returncode == 0, out.stderr
    t = trace(tmp_path / "r", steps=30, trial=0)
    x, r = t["x"], t["r"]
    steps, error_norm = read_scalars(rrd)["/tracking/error_norm"]
    assert steps.tolist() == list(range(30))
    expected = np.linalg.norm(x - r.mean(axis=1, keepdims=True), axis=1)
    np.testing.assert_allclose(error_norm, expected, rtol=1e-12)


def test_join_rerun_takes_the_word_after_the_kind_only_when_it_is_the_argument(
    tmp_path: Path,
) -> None:
    from dat_runtime.cli import join_rerun

    cfg = tmp_path / "host"  # an existing file: a CONFIG, never serve's HOST
    cfg.write_text("")
    assert join_rerun(["--rerun", "save", "a.rrd", "c.toml"]) == ["--rerun", "save a.rrd", "c.toml"]
    assert join_rerun(["--rerun", "save a.rrd"]) == ["--rerun", "save a.rrd"]
    assert join_rerun(["--rerun=connect", "rerun+http://h:9876/proxy"]) == [
        "--rerun=connect rerun+http://h:9876/proxy"
    ]
    assert join_rerun(["--rerun", "serve", "0.0.0.0:9090"]) == ["--rerun", "serve 0.0.0.0:9090"]
    assert join_rerun(["--rerun", "serve", "c.toml"]) == ["--rerun", "serve", "c.toml"]
    assert join_rerun(["--rerun", "serve", str(cfg)]) == ["--rerun", "serve", str(cfg)]
    assert join_rerun(["--rerun", "save", "--out", "d"]) == ["--rerun", "save", "--out", "d"]
    assert join_rerun(["--", "--rerun", "save", "a.rrd"]) == ["--", "--rerun", "save", "a.rrd"]
    assert join_rerun(["--rerun", "spawn", "c.toml"]) == ["--rerun", "spawn", "c.toml"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["simulate", "--trials", "x"], "error: --trials: Input should be a valid integer"),
        (["simulate", "--trails", "3"], "error: --trails: No such option; did you mean --trials?"),
        (["security", "init", "--out", "/tmp/x"], "error: --agents: missing"),
        (["simulate", "--rerun", "save", "dash"], "error: --rerun 'save dash': expected off, "),
        (["theory", "--stages", "0,1"], "error: --stages: stage counts must be >= 1"),
        (["agent", "--id", "x"], "error: --id 'x': expected an agent index"),
        (["monitor", "--zenoh-mode", "bad"], "error: --zenoh-mode 'bad': expected peer or client"),
        (["router", "--heartbeat-s", "0"], "error: --heartbeat-s 0.0: Input should be greater"),
        (["health"], "error: health: no heartbeat file: give PATH or set DAT_HEARTBEAT"),
        (["plot", "/nonexistent"], "error: /nonexistent: not a results directory"),
        (["security", "init", "--agents", "0", "--out", "/tmp/x"], "error: --agents 0: must be"),
        (["security", "init", "--agents", "2", "--out", "/proc/x"], "error: --out /proc/x: cannot"),
        (["run", "--connect", "bogus"], "error: zenoh config connect/endpoints = ['bogus']"),
    ],
)
def test_every_command_refuses_bad_input_in_one_line(
    args: list[str], message: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("DAT_HEARTBEAT", raising=False)
    out = cli(*args)
    assert out.returncode == 2, out.stderr
    assert out.stderr.startswith(message), out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and out.stdout == ""


def test_every_options_help_is_shown_as_written() -> None:
    """Brackets in a help text ("a TOML file of [[faults]] tables", "[HOST[:PORT]]") reach the
    screen as written: the help is rendered with rich markup, which takes an unescaped ``[word]``
    for a tag."""
    import typer

    from dat_runtime.cli import app

    root = typer.main.get_command(app)
    commands = [([name], cmd) for name, cmd in root.commands.items()]  # type: ignore[attr-defined]
    commands += [
        ([name, sub], c)
        for name, cmd in root.commands.items()  # type: ignore[attr-defined]
        for sub, c in getattr(cmd, "commands", {}).items()
    ]
    checked = 0
    for path, cmd in commands:
        texts = [p.help for p in cmd.params if getattr(p, "help", None) and "[" in p.help]
        if not texts:
            continue
        out = cli(*path, "--help", env={"COLUMNS": "2000", "TERMINAL_WIDTH": "2000"})
        assert out.returncode == 0, out.stderr
        shown = " ".join(out.stdout.split())
        for text in texts:
            written = text.replace("\\[", "[")  # rich's escape of a bracket
            assert " ".join(written.split()) in shown, (path, text)
            checked += 1
    assert checked >= 2  # run --faults and the --rerun options at least
