"""A design's files: ``design.json`` first, then the figures and ``design.html``.

``design.json`` is the result; the figures and the page are secondary, each written on
its own: one that fails is named in ``design.json``'s ``output_errors`` and the rest are
still written (a plot never takes the result down with it).

- ``design.png``: per scenario, the trajectory against the plan, ``|F/P|``, ``R_c/R`` and
  the thrust ``P`` along depth, the start against the optimum (each run through the
  ordinary path, `mole_jax.simulate`);
- ``convergence.png``: each start's objective and largest constraint violation at every
  evaluation;
- ``history.csv``: the same numbers;
- ``design.html``: the verdict, the variables before and after, the constraints with
  their prices, the sensitivities, the starts and the figures.
"""

import csv
import html
import json
import math
import pathlib

import numpy as np

from ._design import DesignResult


def write_json(doc: dict, path: pathlib.Path) -> None:
    path.write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")


def _runs(result: DesignResult) -> list[tuple[str, dict, dict]]:
    """(scenario label, start outputs, optimum outputs) per scenario."""
    from .._config import load_run
    from .._outputs import outputs
    from .._simulate import simulate

    out = []
    study = result.study
    for s in range(study.num_scenarios):
        which = s if study.scenarios else None
        pair = []
        for start in (True, False):
            cfg = load_run(result.config(which, start=start), name=study.name)
            sol = simulate(cfg.model, cfg.ts, cfg.solver, name=study.name, throw=False)
            pair.append({k: np.asarray(v) for k, v in outputs(cfg.model, sol).items()})
        out.append((study.scenario_label(s), *pair))
    return out


def plot_design(result: DesignResult, path: pathlib.Path) -> None:
    """``design.png`` (see the module docstring)."""
    from .._plot import pyplot

    plt = pyplot()
    runs = _runs(result)
    tracking = result.problem.structure.tracking
    fig, axes = plt.subplots(
        len(runs), 4, figsize=(16, 3.6 * len(runs)), squeeze=False, layout="constrained"
    )
    for row, (label, start, best) in zip(axes, runs, strict=True):
        a = row[0]
        if tracking:
            a.plot(best["y_ref"], best["x_ref"], "k--", lw=1.2, label="planned")
        a.plot(start["y"], start["x"], "C7", lw=1.2, label="start")
        a.plot(best["y"], best["x"], "C0", lw=1.4, label="optimum")
        a.invert_yaxis()
        a.set_xlabel("horizontal y [m]")
        a.set_ylabel("depth x [m]")
        a.set_title(f"trajectory ({label})", fontsize=10)
        a.legend(fontsize=8)
        panels = [
            ("F_over_P", "|F/P| [1]", True),
            ("Rc_over_R", "R_c/R [1]", False),
            ("P", "thrust P [N]", False),
        ]
        for a, (col, ylabel, absolute) in zip(row[1:], panels, strict=True):
            for o, style, name in ((start, "C7", "start"), (best, "C0", "optimum")):
                v = np.abs(o[col]) if absolute else o[col]
                a.plot(o["x"], v, style, lw=1.2, label=name)
            for c in result.study.constraints:
                metric = {"F_over_P": "max_F_over_P", "Rc_over_R": "max_Rc_over_R", "P": "max_P"}[
                    col
                ]
                if c.metric == metric and c.hi is not None:
                    top = max(float(np.nanmax(np.abs(o[col]))) for o in (start, best))
                    if c.hi <= 3 * top:
                        a.axhline(c.hi, color="C3", ls=":", lw=1, label=f"bound {c.hi:g}")
                    else:  # a line far above the curves would flatten them
                        a.set_title(f"bound {c.hi:g}, off the scale", fontsize=9)
            a.set_xlabel("depth x [m]")
            a.set_ylabel(ylabel)
            a.legend(fontsize=8)
    fig.suptitle(
        f"{result.study.name}: {result.study.objective} "
        f"{result.objective_start:.4g} -> {result.objective:.4g} "
        f"({'converged' if result.converged else 'not converged'})"
    )
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_convergence(result: DesignResult, path: pathlib.Path) -> None:
    """``convergence.png``: objective and largest violation per evaluation, per start."""
    from .._plot import pyplot

    plt = pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4), layout="constrained")
    for i, r in enumerate(result.starts):
        if not r.history:
            continue
        obj = [h["objective"] for h in r.history]
        vio = [max(h["violation"], 1e-16) for h in r.history]
        style = "-" if i == result.best else "-"
        lw = 2.0 if i == result.best else 0.8
        a.plot(obj, style, lw=lw, label=f"start {i + 1}" + (" (best)" if i == result.best else ""))
        b.semilogy(vio, lw=lw)
    unit = result.to_dict()["objective"]["unit"]
    a.set_xlabel("evaluation")
    a.set_ylabel(f"{result.study.objective} (surrogate) [{unit}]")
    a.set_title("objective")
    if len(result.starts) <= 10:
        a.legend(fontsize=8)
    b.set_xlabel("evaluation")
    b.set_ylabel("largest violation [fraction of the bound]")
    b.set_title("constraints (surrogate)")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_history(result: DesignResult, path: pathlib.Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["start", "evaluation", "objective", "violation"])
        for i, r in enumerate(result.starts):
            for k, h in enumerate(r.history):
                w.writerow([i + 1, k + 1, f"{h['objective']:.12g}", f"{h['violation']:.6g}"])


def _fmt(v, digits: int = 5) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "&mdash;"
    if isinstance(v, bool):
        return "yes" if v else "no"
    return f"{v:.{digits}g}" if isinstance(v, int | float) else html.escape(str(v))


def _table(header: list[str], rows: list[list[str]]) -> str:
    head = "".join(f"<th>{h}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _variable_rows(doc: dict) -> list[list[str]]:
    """The variables table's rows: bounds, start, optimum."""
    return [
        [
            f"<code>{html.escape(v['name'])}</code>",
            html.escape(v["unit"]),
            f"[{_fmt(v['lo'])}, {_fmt(v['hi'])}] ({v['scale']})",
            _fmt(v["start"]),
            _fmt(v["optimum"]),
            v["at_bound"] or "&mdash;",
        ]
        for v in doc["variables"]
    ]


def _constraint_rows(doc: dict) -> list[list[str]]:
    """The constraints table's rows: bound, values, price."""
    return [
        [
            f"<code>{c['metric']}</code>",
            " and ".join(
                x
                for x in (
                    c["min"] is not None and f"&ge; {_fmt(c['min'])}",
                    c["max"] is not None and f"&le; {_fmt(c['max'])}",
                )
                if x
            ),
            ", ".join(_fmt(v) for v in c["values"]),
            _fmt(c["satisfied"]),
            _fmt(c["active"]),
            f"{_fmt(c['price'], 4)} {html.escape(c['price_unit'])}",
        ]
        for c in doc["constraints"]
    ]


def _sensitivity_rows(doc: dict) -> list[list[str]]:
    """The sensitivities table's rows."""
    return [
        [
            f"<code>{s['key']}</code>",
            _fmt(s["value"]),
            html.escape(s["unit"]),
            _fmt(s["d_objective_d_key"], 4),
            _fmt(s["d_objective_d_log_key"], 4),
        ]
        for s in doc["sensitivities"]
    ]


def _start_rows(doc: dict) -> list[list[str]]:
    """The starts table's rows, the best one marked."""
    return [
        [
            str(i + 1),
            _fmt(s["objective"]),
            _fmt(s["feasible"]),
            _fmt(s["success"]),
            str(s["iterations"]),
            str(s["evaluations"]),
            _fmt(s["wall_s"], 3),
            "best" if s["best"] else "",
        ]
        for i, s in enumerate(doc["starts"])
    ]


def design_html(doc: dict, figures: list[str]) -> str:
    """``design.html`` from ``design.json``'s content."""
    o = doc["objective"]
    verdict = "converged" if doc["converged"] else "not converged"
    errors = "".join(
        f"<li><b>{html.escape(k)}</b>: {html.escape(v)}</li>"
        for k, v in doc.get("output_errors", {}).items()
    )
    unit = html.escape(o["unit"])
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'>",
        f"<title>{html.escape(doc['name'])}: design</title>",
        "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
        "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;"
        "padding:4px 8px;text-align:left}th{background:#f3f3f3}img{max-width:100%}"
        ".ok{color:#176}.bad{color:#a22}</style></head><body>",
        f"<h1>{html.escape(doc['name'])}: design</h1>",
        f"<p class='{'ok' if doc['converged'] else 'bad'}'><b>{verdict}</b>: "
        f"{html.escape(doc['status'])}</p>",
        f"<p>{o['sense']} <code>{o['metric']}</code>"
        + (f" ({o['aggregate']} over {len(doc['scenarios'])} scenarios)" if o["aggregate"] else "")
        + f": {_fmt(o['start'])} {unit} at the start, <b>{_fmt(o['optimum'])} {unit}</b> at the "
        f"optimum. KKT residual {_fmt(doc['kkt_residual'], 2)}.</p>",
        f"<ul>{errors}</ul>" if errors else "",
        "<h2>Variables</h2>",
        _table(["variable", "unit", "bounds", "start", "optimum", "at bound"], _variable_rows(doc)),
        "<h2>Constraints</h2><p>Values are the exact metrics of the optimum, per scenario. The "
        "price is d(objective*)/d(bound): what relaxing the bound by one unit gains.</p>",
        _table(
            ["metric", "bound", "value(s)", "satisfied", "active", "price"], _constraint_rows(doc)
        ),
        "<h2>Sensitivities</h2><p>d(objective*)/d(key) at the optimum with the design "
        "re-optimised (envelope theorem), per unit of the key and per relative change.</p>",
        _table(
            [
                "key",
                "value",
                "unit",
                f"d obj*/d key [{unit} per unit]",
                f"d obj*/d log key [{unit}]",
            ],
            _sensitivity_rows(doc),
        ),
        "<h2>Starts</h2>",
        _table(
            [
                "start",
                f"objective [{unit}]",
                "feasible",
                "SLSQP success",
                "iterations",
                "evaluations",
                "wall [s]",
                "",
            ],
            _start_rows(doc),
        ),
        "<h2>Figures</h2>",
        *(f"<p><img src='{html.escape(f)}' alt='{html.escape(f)}'></p>" for f in figures),
        "<p>Units: SI (m, kg, s, N, rad).</p></body></html>",
    ]
    return "\n".join(p for p in parts if p)


def write_design(result: DesignResult, folder: pathlib.Path, progress=None) -> dict:
    """Write every file into ``folder``: ``design.json`` first, then each secondary file
    on its own (see the module docstring). Returns ``design.json``'s content."""
    folder = pathlib.Path(folder)
    doc = result.to_dict()
    write_json(doc, folder / "design.json")
    errors: dict[str, str] = {}
    figures = []
    for name, fn in (
        ("history.csv", write_history),
        ("design.png", plot_design),
        ("convergence.png", plot_convergence),
    ):
        try:
            if progress is not None:
                with progress.phase(f"writing {name}"):
                    fn(result, folder / name)
            else:
                fn(result, folder / name)
            if name.endswith(".png"):
                figures.append(name)
        except Exception as e:  # noqa: BLE001 (a secondary file never loses the result)
            errors[name] = f"{type(e).__name__}: {e}"
    if errors:
        doc["output_errors"] = errors
        write_json(doc, folder / "design.json")
    try:
        (folder / "design.html").write_text(design_html(doc, figures))
    except Exception as e:  # noqa: BLE001
        doc.setdefault("output_errors", {})["design.html"] = f"{type(e).__name__}: {e}"
        write_json(doc, folder / "design.json")
    return doc
