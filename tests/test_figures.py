"""``mole-jax figures`` and `mole_jax.paper`: one cheap figure end to end, under its own
reading and under every reading (the claims themselves are tested in test_sweep.py on
small sweeps; the full command takes a few minutes)."""

import json
import pathlib

import pytest

from mole_jax.cli import main
from mole_jax.paper import (
    DEFAULT_READING,
    FIGURES,
    READINGS,
    FigureResult,
    FigureSpec,
    Finding,
    render_markdown,
    render_matrix,
    write_figures,
)


@pytest.mark.slow
def test_figures_cli_one_figure(tmp_path, capsys):
    out = tmp_path / "figs"
    assert main(["figures", "--only", "11", "--out", str(out)]) == 0
    assert (out / "fig11_deflection.png").stat().st_size > 10_000
    md = (out / "figures.md").read_text()
    assert "## Fig. 11" in md and "**Paper:**" in md and "**Verdict:" in md
    (fig,) = json.loads((out / "figures.json").read_text())
    assert fig["number"] == "11"
    # Case II: theta settles at an equilibrium that grows with Mbar (reproduced).
    assert [f["verdict"] for f in fig["findings"]] == ["reproduced", "reproduced"]
    err = capsys.readouterr().err
    assert "Fig. 11" in err


def test_figures_cli_unknown_figure(tmp_path, capsys):
    out = tmp_path / "figs"
    assert main(["figures", "--only", "13", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "'13'" in err
    assert not out.exists()


# The paper's figures that mole_jax regenerates and the section each illustrates, written
# from the paper (not from the registry), in the paper's order.
PAPER_FIGURES = {
    "8": "3.1", "9": "3.2", "10": "4.1.1", "11": "4.1.2", "12": "4.1.3", "14-15": "4.2",
    "16-17": "4.3.1", "18": "4.3.2", "19": "4.3.3", "20": "4.4.1", "21": "4.4.2", "22": "4.4.2",
}  # fmt: skip
DOCS = pathlib.Path(__file__).resolve().parents[1] / "docs" / "figures"


def test_figure_registry():
    """The registry holds the paper's figures, each under its section and drawing one PNG
    per figure number it covers; each PNG is the one shipped in docs/figures."""
    assert list(FIGURES) == list(PAPER_FIGURES)
    for name, section in PAPER_FIGURES.items():
        spec = FIGURES[name]
        assert isinstance(spec, FigureSpec) and spec.number == name
        assert spec.title.endswith(f"(Section {section})"), spec.title
        first, _, last = name.partition("-")
        numbers = range(int(first), int(last or first) + 1)
        assert sorted(int(png[3:5]) for png in spec.plots) == list(numbers), spec.plots
        for png in spec.plots:
            assert (DOCS / png).is_file(), png


def test_readings_map(tmp_path):
    """Fig. 11 under every reading: each finding names all eight readings (open loop:
    the lateral ones share the independent runs), and the default reading's verdict is the
    figure's own."""
    (res,) = write_figures(tmp_path, only=["11"], readings="all")
    names = {r.name for r in READINGS}
    assert len(names) == 8 and "incremental/independent/paper" in names
    assert res.reading == DEFAULT_READING.name and res.fixed == {"actuation": "n/a: open loop"}
    assert set(res.seconds) == {r.name for r in READINGS if r.actuation == "independent"}
    for f in res.findings:
        assert set(f.readings) == names
        assert f.readings[DEFAULT_READING.name] == f.verdict
        for r in READINGS:  # actuation does not enter an open-loop run
            assert f.readings[r.name] == f.readings[r.name.replace("lateral", "independent")]
    (fig,) = json.loads((tmp_path / "figures.json").read_text())
    assert set(fig["findings"][0]["readings"]) == names
    assert "## Readings" in (tmp_path / "figures.md").read_text()


def test_unknown_readings(tmp_path):
    with pytest.raises(ValueError, match="did you mean 'all'"):
        write_figures(tmp_path, only=["11"], readings="al")
    with pytest.raises(ValueError, match="memory must be one of"):
        write_figures(tmp_path, only=["11"], readings=["soft/independent/paper"])


def _fake_results():
    """Every figure's claims, with made-up verdicts, as the runner would report them."""
    results = []
    for spec in FIGURES.values():
        findings = [
            Finding(c.claim, "numbers", "reproduced", {r.name: "partly" for r in READINGS})
            for c in spec.checks
        ]
        results.append(
            FigureResult(
                spec.number,
                spec.title,
                list(spec.plots),
                spec.setup,
                findings,
                reading=spec.reading.name,
                fixed=dict(spec.fixed),
                reading_note=spec.reading_note,
            )
        )
    return results


def test_matrix_lists_every_claim_once():
    results = _fake_results()
    matrix = render_matrix(results, READINGS)
    rows = [line for line in matrix.splitlines() if line.startswith("| ") and "." in line[:9]]
    claims = [(r.number, k, f.claim) for r in results for k, f in enumerate(r.findings, 1)]
    assert len(claims) == 25 and len(rows) == 25
    for number, k, claim in claims:
        assert sum(line.startswith(f"| {number}.{k} ") for line in rows) == 1
        assert sum(claim[:60].replace("|", "/") in line for line in rows) == 1
    # one column per reading, and the counts per reading
    assert rows[0].count("|") == len(READINGS) + 2
    assert "| partly | " + " | ".join(["25"] * 8) + " |" in matrix
    md = render_markdown(results, 1.0, readings=READINGS)
    assert md.count(matrix.rstrip("\n")) == 1 and "Fig. 18: its own reading" in md
