"""The ``mole-jax`` command line: `mole-jax simulate` end to end (files, columns, summary,
atomicity), the output options shared by every command (checked before any work), plan
warnings on the console, and `plot_sweep` for few and many members."""

import csv
import json
import textwrap

import numpy as np
import pytest

import mole_jax as mj
from mole_jax.cli import COMMANDS, build_parser, main

#: A one-second open-loop run: the cheapest real simulation.
QUICK = "[drive]\nthrust = 5.0\nduration = 1.0\n"


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "default"
    assert main(["simulate", "--out", str(out), "--quiet"]) == 0
    return out


@pytest.fixture
def quick_config(tmp_path):
    config = tmp_path / "quick.toml"
    config.write_text(QUICK)
    return config


@pytest.mark.slow
def test_default_run_files(default_run, capsys):
    names = sorted(p.name for p in default_run.iterdir())
    assert names == ["summary.json", "trajectory.csv", "trajectory.png"]
    assert (default_run / "trajectory.png").stat().st_size > 20_000


def test_trajectory_columns(default_run):
    with open(default_run / "trajectory.csv") as f:
        reader = csv.reader(f)
        header = next(reader)
        rows = list(reader)
    assert header[: len(mj.TRAJECTORY_COLUMNS)] == list(mj.TRAJECTORY_COLUMNS)
    data = np.array([[float(v) if v else np.nan for v in row] for row in rows])
    t = data[:, 0]
    assert t[0] == 0.0 and t[-1] == pytest.approx(5003.0943, rel=1e-6)
    assert np.all(np.diff(t) > 0)
    assert not np.any(np.isinf(data))
    col = {name: data[:, i] for i, name in enumerate(header)}
    assert col["x"][-1] == pytest.approx(9.61207, rel=1e-5)  # the reference's final depth
    assert np.all(np.isfinite(col["x_ref"]))
    np.testing.assert_allclose(col["F_M"], col["M"] / 0.8, rtol=1e-9, atol=1e-15)


def test_summary(default_run):
    s = json.loads((default_run / "summary.json").read_text())
    assert s["mole_jax_version"] == mj.__version__
    assert s["configuration"]["control"]["kp"] == [1e3, 8e3, 1e4]
    assert s["solver"]["status"] == "ok" and s["solver"]["num_steps"] > 0
    m = s["metrics"]
    assert m["max_Rc_over_R"] == pytest.approx(1.0351, rel=1e-3)
    assert m["work"] > 0 and m["rms_error"] > 0
    assert s["scales"]["t1"] == pytest.approx(2 * np.pi * np.sqrt(0.1))
    assert s["columns"]["P"] == "N"


def test_summary_defines_every_metric(default_run):
    s = json.loads((default_run / "summary.json").read_text())
    defs = s["metric_definitions"]
    assert set(defs) == set(s["metrics"])
    assert "|F/P|" in defs["max_F_over_P"] and defs["max_F_over_P"].endswith(", 1")
    assert defs["rms_error"].split(";")[0].endswith(", m") and "J" in defs["work"]
    assert s["warnings"] == []  # Table 2's plan holds its tangent to the total depth


@pytest.mark.slow
def test_open_loop_run_leaves_ref_columns_empty(tmp_path):
    config = tmp_path / "pen.toml"
    config.write_text('gravity = "earth"\n[drive]\nthrust_bar = 30.0\nduration = 20.0\n')
    out = tmp_path / "pen"
    assert main(["simulate", str(config), "--out", str(out), "--quiet"]) == 0
    with open(out / "trajectory.csv") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
    assert rows[-1]["x_ref"] == "" and rows[-1]["Rc_over_R"] == ""
    assert float(rows[-1]["P"]) == pytest.approx(300.0)
    s = json.loads((out / "summary.json").read_text())
    assert s["mode"] == "open_loop" and s["metrics"]["rms_error"] is None


def test_force_updates_in_place_and_keeps_other_files(tmp_path, quick_config):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    (out / "trajectory.csv").write_text("an old run\n")
    (out / "notes").mkdir()
    (out / "notes" / "a.txt").write_text("also mine")
    assert main(["simulate", str(quick_config), "--out", str(out), "--force", "--quiet"]) == 0
    assert (out / "keep.txt").read_text() == "mine"
    assert (out / "notes" / "a.txt").read_text() == "also mine"
    assert (out / "trajectory.csv").read_text().startswith("t,x,y,")
    assert {p.name for p in out.iterdir()} == {
        "keep.txt", "notes", "trajectory.csv", "summary.json", "trajectory.png",
    }  # fmt: skip
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "quick.toml"]


def test_empty_existing_folder_needs_no_force(tmp_path, quick_config):
    out = tmp_path / "out"
    out.mkdir()
    assert main(["simulate", str(quick_config), "--out", str(out), "--quiet"]) == 0
    assert (out / "summary.json").is_file()


@pytest.fixture
def no_work(monkeypatch):
    """Make every load/compute entry point of the commands fail the test if called."""

    def called(*args, **kwargs):
        pytest.fail("the command started work before checking --out")

    import mole_jax._calibrate
    import mole_jax._config
    import mole_jax._run
    import mole_jax._sweep

    for module, name in [
        (mole_jax._config, "load_run"),
        (mole_jax._run, "run"),
        (mole_jax._sweep, "load_sweep"),
        (mole_jax._sweep, "prepare"),
        (mole_jax._calibrate, "load_study"),
        (mole_jax._calibrate, "calibrate"),
    ]:
        monkeypatch.setattr(module, name, called, raising=False)


def _inputs(tmp_path, quick_config):
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(QUICK + '[sweep]\n"drive.thrust" = [1.0, 2.0]\n')
    study = tmp_path / "study.toml"
    study.write_text('[fit]\nparameters = ["damping.cx"]\n[[reference]]\ndata = "d.csv"\n')
    return {"simulate": [str(quick_config)], "sweep": [str(sweep)], "calibrate": [str(study)]}


@pytest.mark.parametrize("command", ["simulate", "sweep", "calibrate"])
def test_out_is_a_file(tmp_path, capsys, quick_config, no_work, command):
    out = tmp_path / "results.txt"
    out.write_text("not a folder")
    argv = [command, *_inputs(tmp_path, quick_config)[command], "--out", str(out), "--quiet"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith(f"mole-jax {command}: error: --out {out}") and "file" in err
    assert out.read_text() == "not a folder"
    # Below a file is no better: refused before any work as well.
    assert main([command, *argv[1:-3], "--out", str(out / "sub"), "--quiet"]) == 2
    assert "not a folder" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["simulate", "sweep", "calibrate"])
def test_out_non_empty_needs_force(tmp_path, capsys, quick_config, no_work, command):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    argv = [command, *_inputs(tmp_path, quick_config)[command], "--out", str(out), "--quiet"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert "not empty" in err and "--force" in err and "keep.txt" in err
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]


def test_the_library_names_the_folder_and_the_command_line_its_options(tmp_path):
    """`check_out_dir` says what is wrong with the folder, in no command's terms; the
    command line adds ``--out`` and, where it would help, ``--force`` (above)."""
    from mole_jax._io import OutputError, check_out_dir

    (tmp_path / "keep.txt").write_text("mine")
    with pytest.raises(OutputError) as e:
        check_out_dir(tmp_path)
    assert str(e.value) == f"{tmp_path} is a folder that is not empty (1 entry: keep.txt)"
    assert e.value.forcible and e.value.folder == tmp_path
    assert check_out_dir(tmp_path, force=True) == tmp_path


def test_failed_run_writes_nothing_into_existing_folder(tmp_path, capsys, monkeypatch):
    import mole_jax._run

    def broken(result, out):
        (out / "trajectory.csv").write_text("half")
        raise RuntimeError("disk full")

    monkeypatch.setattr(mole_jax._run, "write_run", broken)
    config = tmp_path / "quick.toml"
    config.write_text(QUICK)
    out = tmp_path / "out"
    out.mkdir()
    (out / "trajectory.csv").write_text("previous")
    with pytest.raises(RuntimeError, match="disk full"):
        main(["simulate", str(config), "--out", str(out), "--force", "--quiet"])
    assert [p.name for p in out.iterdir()] == ["trajectory.csv"]
    assert (out / "trajectory.csv").read_text() == "previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "quick.toml"]


@pytest.mark.slow
def test_plan_overshoot_warning_on_stderr(tmp_path, capsys):
    # R_s = 300 m, 3 deg: the arc ends at 2 + 300 sin 3 deg = 17.7 m, below total_depth
    # 10 m. plan.duration = 1 s keeps the run short.
    config = tmp_path / "overshoot.toml"
    config.write_text("[plan]\nradius = 300.0\nduration = 1.0\n")
    out = tmp_path / "out"
    assert main(["simulate", str(config), "--out", str(out), "--quiet"]) == 0
    err = capsys.readouterr().err
    (line,) = [w for w in err.splitlines() if w.startswith("warning: ")]
    assert "plan.total_depth (10 m)" in line and "17.7" in line
    s = json.loads((out / "summary.json").read_text())
    assert s["warnings"] == [line.removeprefix("warning: ")]
    assert s["configuration"]["plan"]["warnings"] == s["warnings"]


def test_help_lists_every_command(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for command in COMMANDS:
        assert f"    {command} " in text, command
    assert "SI" in text and "deg/30 m" in text
    assert "MODEL.md" not in text and "INTERFACE.md" not in text
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for command, p in sub.choices.items():
        help_text = p.format_help()
        assert "MODEL.md" not in help_text and "INTERFACE.md" not in help_text
        if command != "config":
            assert "--force" in help_text and "--quiet" in help_text, command


def test_config_prints_toml(capsys):
    import tomllib

    import mole_jax._config

    if not hasattr(mole_jax._config, "default_config_toml"):
        pytest.skip("default_config_toml is not there yet")
    assert main(["config"]) == 0
    raw = tomllib.loads(capsys.readouterr().out)
    assert "plan" in raw and "solver" in raw


def test_interrupt_writes_nothing(tmp_path, capsys, monkeypatch, quick_config):
    import mole_jax._run

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(mole_jax._run, "run", interrupted)
    out = tmp_path / "out"
    assert main(["simulate", str(quick_config), "--out", str(out), "--quiet"]) == 130
    assert "interrupted; nothing written" in capsys.readouterr().err
    assert not out.exists()


# --------------------------------------------------------------------------------------
# plot_sweep
# --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sweeps():
    """Open-loop one-second sweeps of 1 and 20 members (one compiled batch for both)."""
    base = {"drive": {"duration": 1.0}}
    one = mj.sweep(base, {"drive.thrust": [5.0]}, num_save=6, chunk_size=1)
    grid = {"drive.thrust": list(np.linspace(1.0, 20.0, 5)), "robot.a_over_b": [0.5, 1, 2, 4]}
    many = mj.sweep(base, grid, num_save=6, chunk_size=1)
    return one, many


@pytest.mark.slow
@pytest.mark.parametrize("which", [0, 1], ids=["1 member", "20 members"])
def test_plot_sweep_writes_both_pngs(tmp_path, sweeps, which):
    ds = sweeps[which]
    assert ds.attrs["num_members"] == (1, 20)[which]
    assert mj.plot_sweep(ds, tmp_path) == ["sweep_depth.png", "sweep_metrics.png"]
    for name in ("sweep_depth.png", "sweep_metrics.png"):
        assert (tmp_path / name).stat().st_size > 20_000, name


def test_many_curves_are_one_collection_broken_where_not_finite():
    """`plot_sweep` draws many members' curves as one collection a panel: each curve's
    finite runs, as a plotted line breaks at NaN (a lone finite point draws nothing)."""
    from mole_jax._plot import pyplot
    from mole_jax._sweep._plots import _add_curves

    plt = pyplot()
    fig, ax = plt.subplots()
    s = np.linspace(0.0, 1.0, 6)
    whole = np.column_stack([s, s**2])
    broken = whole.copy()
    broken[2, 1] = np.nan  # rows 0-1 and 3-5 remain
    lone = np.full_like(whole, np.nan)
    lone[4] = [0.5, 0.5]  # a single finite point: nothing drawn
    _add_curves(ax, [whole, broken, lone], ["red", "green", "blue"], 1.0, 1.0)
    (lc,) = ax.collections
    segments = lc.get_segments()
    assert [len(seg) for seg in segments] == [6, 2, 3]
    np.testing.assert_array_equal(segments[2], whole[3:])
    import matplotlib.colors as mcolors

    expected = [mcolors.to_rgba(c) for c in ("red", "green", "green")]
    np.testing.assert_array_equal(lc.get_colors(), expected)
    assert ax.get_xlim()[0] < 0.0 < 1.0 < ax.get_xlim()[1]  # scaled to the curves
    plt.close(fig)


def test_plot_sweep_cli_example(tmp_path, capsys):
    f = tmp_path / "sweep.toml"
    f.write_text(
        textwrap.dedent(
            """
            [drive]
            duration = 1.0
            [sweep]
            num_save = 6
            chunk_size = 1
            "drive.thrust" = [2.0, 4.0, 8.0]
            """
        )
    )
    out = tmp_path / "out"
    assert main(["sweep", str(f), "--out", str(out), "--quiet"]) == 0
    assert {p.name for p in out.iterdir()} == {
        "sweep.zarr", "sweep.nc", "summary.csv", "sweep_depth.png", "sweep_metrics.png",
    }  # fmt: skip
    assert "wrote" in capsys.readouterr().out


@pytest.mark.slow
def test_console_entry_exits_at_once_with_its_output_and_status(tmp_path, capsys):
    """`mole_jax.cli.entry` (the console script, ``python -m mole_jax``) skips the
    interpreter's teardown: its piped output must still arrive whole (flushed first), its
    exit status be `main`'s, and a running non-daemon thread be waited for."""
    import os
    import subprocess
    import sys

    assert main(["config"]) == 0
    expected = capsys.readouterr().out
    # One write smaller than the output buffer: it stays there until flushed (where
    # output is buffered, as it is unless PYTHONUNBUFFERED is set).
    assert 0 < len(expected.encode()) < 8192
    buffered = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}
    ok = subprocess.run([sys.executable, "-m", "mole_jax", "config"], capture_output=True,
                        text=True, env=buffered)  # fmt: skip
    assert ok.returncode == 0 and ok.stdout == expected
    bad = tmp_path / "bad.toml"
    bad.write_text("[plan]\nradius = -1.0\n")
    cmd = [sys.executable, "-m", "mole_jax", "simulate", str(bad), "--out", str(tmp_path / "o")]
    failed = subprocess.run(cmd, capture_output=True, text=True)
    assert failed.returncode == 2 and "plan.radius" in failed.stderr
    # A thread still writing when `main` returns: the exit waits for it.
    marker = tmp_path / "written"
    script = textwrap.dedent(f"""
        import threading, time
        import mole_jax.cli as cli

        def late():
            time.sleep(0.5)
            open({str(marker)!r}, "w").write("done")

        def main():
            threading.Thread(target=late).start()
            return 4

        cli.main = main
        cli.entry()
    """)
    waited = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert waited.returncode == 4, waited.stderr
    assert marker.read_text() == "done"


@pytest.mark.parametrize("command", ["simulate", "sweep"])
def test_a_bad_option_gets_the_commands_usage(capsys, command):
    with pytest.raises(SystemExit) as e:
        main([command, "--outt", "x"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(f"usage: mole-jax {command} ")
    assert f"mole-jax {command}: error: unrecognized arguments: --outt" in err


def test_a_read_only_file_system_is_named(tmp_path, capsys, monkeypatch, quick_config):
    """EROFS is "read-only file system", not "permission denied": where the folder is
    checked before any work (a read-only mount, as ``statvfs`` reports it), where its lock
    is taken, and where its files are written (one line, exit 2, nothing written)."""
    import errno
    import os

    import mole_jax._io
    import mole_jax._run
    import mole_jax.cli._output

    out = tmp_path / "out"

    class Mount:
        f_flag = os.ST_RDONLY

    with monkeypatch.context() as m:
        m.setattr(mole_jax._io.os, "access", lambda *a, **k: False)
        m.setattr(mole_jax._io.os, "statvfs", lambda path: Mount)
        assert main(["simulate", str(quick_config), "--out", str(out), "--quiet"]) == 2
        err = capsys.readouterr().err.strip()
        assert err == f"mole-jax simulate: error: --out {out}: cannot write into {tmp_path} " \
            "(read-only file system)"  # fmt: skip
        Mount.f_flag = 0  # a writable mount: the permissions refused it
        assert main(["simulate", str(quick_config), "--out", str(out), "--quiet"]) == 2
        assert capsys.readouterr().err.strip().endswith("(permission denied)")

    def refused(*args, **kwargs):
        raise OSError(errno.EROFS, "Read-only file system", str(out))

    with monkeypatch.context() as m:
        m.setattr(mole_jax.cli._output, "hold", refused)
        assert main(["simulate", str(quick_config), "--out", str(out), "--quiet"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and err.endswith("(read-only file system)"), err

    def write_refused(result, stage):
        (stage / "trajectory.csv").write_text("half")
        raise OSError(errno.EROFS, "Read-only file system", str(stage / "summary.json"))

    monkeypatch.setattr(mole_jax._run, "write_run", write_refused)
    assert main(["simulate", str(quick_config), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err == (f"mole-jax simulate: error: --out {out}: could not write its files "
                   "(read-only file system); none of those staged were moved into it")  # fmt: skip
    assert sorted(p.name for p in tmp_path.iterdir()) == ["quick.toml"]


def test_wall_time_covers_writing(tmp_path, capsys, monkeypatch, quick_config):
    """The summary's and the console's wall time for the whole command include writing the
    files (here made 1 s slower), beside the solver's own (solve and outputs)."""
    import time

    import mole_jax._run

    write_run = mole_jax._run.write_run

    def slow(result, stage):
        write_run(result, stage)
        time.sleep(1.0)

    monkeypatch.setattr(mole_jax._run, "write_run", slow)
    out = tmp_path / "out"
    start = time.perf_counter()
    assert main(["simulate", str(quick_config), "--out", str(out)]) == 0
    whole = time.perf_counter() - start
    s = json.loads((out / "summary.json").read_text())
    command, solve = s["command_wall_time_s"], s["solver"]["wall_time_s"]
    assert solve + 1.0 < command <= whole
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert f"{solve:.2f} s solving; {command:.2f} s wall in all" in line
