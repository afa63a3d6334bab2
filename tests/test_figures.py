"""``mole-jax figures``: one cheap figure end to end (the claims are tested in
test_sweep.py on small sweeps; the full command takes about two minutes)."""

import json

import pytest

from mole_jax._cli import main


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


@pytest.mark.parametrize("name", ["8", "14-15", "22"])
def test_figure_registry(name):
    from mole_jax._figures import FIGURES

    assert callable(FIGURES[name])
