"""Configuration: the embedded default, every graph kind, and the promised one-line errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dat_runtime import config
from dat_runtime.errors import ConfigError

from .conftest import paper

ROOT = Path(__file__).resolve().parents[1]


def test_configs_dir_holds_the_embedded_default() -> None:
    shipped = (ROOT / "configs" / "paper_example.toml").read_text()
    embedded = (ROOT / "dat_runtime" / "configs" / "paper_example.toml").read_text()
    assert shipped == embedded
    assert config.load(ROOT / "configs" / "paper_example.toml") == config.load_default()


def test_default_is_the_paper_example() -> None:
    cfg = config.load()
    p = config.resolve(cfg)
    assert p.n_agents == 4 and p.edges.tolist() == [[0, 1], [1, 2], [2, 3]]
    assert p.drop_prob.tolist() == [0.5] * 3 and p.drop_model == "per-link"
    assert (p.tau, p.eps, p.alpha, p.k_x, p.k_r) == (5, 0.125, 0.5, 0.5, 0.5)
    assert p.phi.tolist() == [0.01] * 4 and p.psi.tolist() == [1.0] * 4 and p.h.tolist() == [1] * 4


@pytest.mark.parametrize(
    ("graph", "n", "n_edges"),
    [
        ("{kind='path', agents=7}", 7, 6),
        ("{kind='ring', agents=7}", 7, 7),
        ("{kind='star', agents=7}", 7, 6),
        ("{kind='complete', agents=7}", 7, 21),
        ("{kind='grid', rows=3, cols=4}", 12, 17),
        ("{kind='edges', agents=3, edges=[[0, 1], [2, 1]]}", 3, 2),
    ],
)
def test_graph_kinds(graph: str, n: int, n_edges: int) -> None:
    p = paper(
        f"graph={graph}",
        "reference.input={kind='zero'}",
        "reference.initial=0.0",
        "algorithm.epsilon=0.05",
    )
    assert p.n_agents == n and len(p.edges) == n_edges
    assert np.all(p.edges[:, 0] < p.edges[:, 1])


@pytest.mark.parametrize("kind", ["erdos-renyi", "geometric"])
def test_random_graphs_are_seeded(kind: str) -> None:
    extra = "prob=0.5" if kind == "erdos-renyi" else "radius=0.5"
    overrides = ["reference.input={kind='zero'}", "reference.initial=0.0", "algorithm.epsilon=0.02"]
    a = paper(f"graph={{kind='{kind}', agents=20, {extra}, seed=3}}", *overrides)
    b = paper(f"graph={{kind='{kind}', agents=20, {extra}, seed=3}}", *overrides)
    c = paper(f"graph={{kind='{kind}', agents=20, {extra}, seed=4}}", *overrides)
    assert np.array_equal(a.edges, b.edges) and not np.array_equal(a.edges, c.edges)


def test_per_edge_drop_probabilities_and_input_schedules() -> None:
    p = paper(
        "network.drop_prob=[0.1, 0.2, 0.3]",
        "reference.input=[{kind='zero'}, {kind='window', value=0.5, start=2, stop=6}, "
        "{kind='exponential', amplitude=1.0, rate=0.5}, "
        "{kind='piecewise', segments=[{start=0, stop=2, value=1.0}, "
        "{start=5, stop=6, value=-3.0}]}]",
    )
    assert p.drop_prob.tolist() == [0.1, 0.2, 0.3]
    np.testing.assert_allclose(p.r_star, [1.0, 2.0 + 2.0, 3.0 + 2.0, 4.0 + 2.0 - 3.0])
    np.testing.assert_allclose(p.inputs[1].values(np.arange(8)), [0, 0, 0.5, 0.5, 0.5, 0.5, 0, 0])


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (
            ["graph={kind='edges', agents=4, edges=[[0, 1], [2, 3]]}"],
            "graph: the edges graph is disconnected",
        ),
        (["network.drop_prob=1.0"], "network.drop_prob: Input should be less than 1"),
        (
            ["network.drop_prob=-0.1"],
            "network.drop_prob: Input should be greater than or equal to 0",
        ),
        (["network.drop_prob=[0.1, 0.2]"], "network.drop_prob: expected one number or a list of 3"),
        (["reference.phi=-0.01"], "reference.phi: a variance cannot be negative"),
        (["reference.psi=0.0"], "reference.psi: the measurement noise variance must be > 0"),
        (["reference.h=[1, 1, 0, 1]"], "reference.h: the measurement gain must be > 0"),
        (["init.p=-1.0"], "init.p: a mean-squared error cannot be negative"),
        (["init.x=[1, 2]"], "init.x: expected a number, 4 numbers"),
        (["network.loss=0.1"], "network.loss: unknown key"),
        (["colour=1"], "colour: unknown key"),
        (
            ["network.drop_model='sometimes'"],
            "network.drop_model: Input should be 'per-link' or 'per-direction'",
        ),
        (["graph={kind='geometric', agents=5}"], "graph.radius: Field required"),
        (["algorithm.tau=-1"], "algorithm.tau: Input should be greater than or equal to 0"),
        (
            ["reference.input={kind='exponential', amplitude=1.0, rate=1.0}"],
            "rate: Input should be less than 1",
        ),
        (
            ["algorithm.epsilon=0.6"],
            "algorithm.epsilon = 0.6 is outside (0, 1/(2 d̄_max)) = (0, 0.5)",
        ),
        (["algorithm.alpha=0.9"], "algorithm.alpha = 0.9 is outside (0, 1 − ε d̄_max) = (0, 0.875)"),
        (["algorithm.k_x=1.0"], "algorithm.k_x = 1 is outside (0, 1)"),
        (["algorithm.k_r=0.0"], "algorithm.k_r = 0 is outside (0, 1)"),
    ],
)
def test_bad_input_is_one_line_naming_the_field(overrides: list[str], message: str) -> None:
    with pytest.raises(ConfigError) as err:
        config.resolve(config.load(None, overrides))
    text = str(err.value)
    assert message in text and "\n" not in text


def test_inadmissible_gains_run_when_explicitly_allowed() -> None:
    cfg = config.load(None, ["algorithm.epsilon=0.6"])
    assert config.resolve(cfg, allow_inadmissible=True).eps == 0.6
    cfg = config.load(None, ["algorithm.epsilon=0.6", "algorithm.allow_inadmissible=true"])
    assert config.resolve(cfg).eps == 0.6


def test_file_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such file"):
        config.load(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[graph\nkind = 1")
    with pytest.raises(ConfigError, match="invalid TOML"):
        config.load(bad)
    with pytest.raises(ConfigError, match=r"expected dotted\.key=value"):
        config.load(None, ["algorithm.tau"])
    with pytest.raises(ConfigError, match="is not a table"):
        config.load(None, ["run.steps.x=1"])


def test_set_parses_toml_values_and_bare_words() -> None:
    cfg = config.load(
        None,
        [
            "network.drop_model=per-direction",
            "algorithm.stages=3",
            "reference.initial=[0.5, 1, 2, 3]",
        ],
    )
    assert cfg.network.drop_model == "per-direction" and cfg.algorithm.stages == 3
    assert cfg.reference.initial == [0.5, 1.0, 2.0, 3.0]


def test_uniform_initial_references_are_seeded() -> None:
    spread = "reference.initial={kind='uniform', low=-1.0, high=3.0, seed=5}"
    a, b = paper(spread).r0, paper(spread).r0
    assert np.array_equal(a, b) and np.all((a >= -1) & (a < 3)) and len(np.unique(a)) == 4
    with pytest.raises(ConfigError, match="high must be >= low"):
        paper("reference.initial={kind='uniform', low=1.0, high=0.0}")


def test_shipped_configs_load() -> None:
    # configs/faults-*.toml are fault plans, laid over a config (tests/test_fault_plan.py)
    names = [p.name for p in (ROOT / "configs").glob("*.toml")]
    assert sorted(n for n in names if not n.startswith("faults-")) == [
        "geometric_10k.toml",
        "paper_example.toml",
    ]


def test_the_shipped_paper_example_is_the_papers() -> None:
    params = config.resolve(config.load(ROOT / "configs" / "paper_example.toml"))
    assert params.n_agents == 4 and params.edges.tolist() == [[0, 1], [1, 2], [2, 3]]
    assert (params.tau, params.stages) == (5, 10)
    np.testing.assert_array_equal(params.drop_prob, [0.5, 0.5, 0.5])
    # r* = r(0) + Σ_k a ρ^k = r(0) + a / (1 − ρ), with ρ = 0.98 and a = ±0.02, ±0.04
    np.testing.assert_allclose(params.r_star, [2.0, 1.0, 5.0, 2.0], rtol=1e-12)


def test_the_shipped_geometric_10k_has_its_stated_size() -> None:
    from dat_runtime.core import graph

    params = config.resolve(config.load(ROOT / "configs" / "geometric_10k.toml"))
    n, radius = 10_000, 0.019
    assert params.n_agents == n and (params.tau, params.stages) == (5, 10)
    edges = params.edges
    assert graph.is_connected(edges, n)
    assert len({(int(i), int(j)) for i, j in edges}) == len(edges)  # no edge twice
    np.testing.assert_array_equal(params.drop_prob, np.full(len(edges), 0.5))
    # mean degree of n uniform points in the unit square linked within r (the border cuts the
    # disc): (n − 1)(π r² − 8 r³ / 3 + r⁴ / 2) ≈ 11.16, its standard deviation about 0.05
    expected = (n - 1) * (np.pi * radius**2 - 8 * radius**3 / 3 + radius**4 / 2)
    assert abs(2 * len(edges) / n - expected) < 0.25, 2 * len(edges) / n
    # the config's comment: the largest expected degree d̄_max = 0.5 · the largest degree = 13
    degree = np.bincount(edges.ravel(), minlength=n)
    assert 0.5 * degree.max() == 13
    # initial references uniform on [0, 10): their mean 5 ± 0.03 (5 standard errors: 0.15)
    assert ((params.r_star >= 0) & (params.r_star < 10)).all()
    assert abs(params.r_star.mean() - 5.0) < 0.15


@pytest.mark.parametrize(
    "override",
    [
        "reference.phi=nan",
        "reference.initial=inf",
        "algorithm.epsilon=nan",
        "init.x=[1, 2, nan, 4]",
    ],
)
def test_nan_and_inf_are_refused(override: str) -> None:
    with pytest.raises(ConfigError, match="finite number"):
        config.resolve(config.load(None, [override]))


def test_unreadable_and_malformed_files(tmp_path: Path) -> None:
    latin = tmp_path / "latin.toml"
    latin.write_bytes("[graph]\nkind = 'p\xe4th'\n".encode("latin-1"))
    with pytest.raises(ConfigError, match="not UTF-8 text"):
        config.load(latin)
    listed = tmp_path / "list.json"
    listed.write_text("[1, 2]")
    with pytest.raises(ConfigError, match="top level must be a table"):
        config.load(listed, ["run.steps=3"])


def test_lemma4_without_alpha_is_nan_not_a_crash() -> None:
    from dat_runtime.core import theory

    params = paper("algorithm.alpha=0.0", allow_inadmissible=True)
    assert np.isnan(theory.lemma4(params)).all()
