"""``fit.html``: the fit as a reader wants it, beside ``fit.json``.

One self-contained page (the figures are the PNGs written beside it): the verdict and
the cost, the analyses that failed (if any), the parameters with their standard errors
and intervals, what the data cannot determine (in words), the correlation matrix,
outliers and samples on plan jumps, multi-start optima, posterior summaries if sampled,
and the figures (fit against data per reference, residuals with outliers circled,
profiles, convergence history).
"""

import html
import math

#: Correlations beyond this magnitude are highlighted.
_HIGHLIGHT = 0.95


def _fmt(v, digits: int = 4) -> str:
    if v is None:
        return "&mdash;"
    if isinstance(v, float) and not math.isfinite(v):
        return "&mdash;"
    return f"{v:.{digits}g}" if isinstance(v, float | int) else html.escape(str(v))


def _table(header: list[str], rows: list[list[str]]) -> str:
    head = "".join(f"<th>{h}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _parameters(doc: dict) -> str:
    names = doc["correlation"]["parameters"]
    values = doc["fitted_values"]
    profiles = {p["parameter"]: p for p in doc.get("profiles") or []}
    posterior = (doc.get("posterior") or {}).get("parameters", {})
    rows = []
    for name in names:
        v, e = values[name]["value"], values[name]["std_error"]
        rel = None if e is None or v == 0 else e / abs(v)
        pr = profiles.get(name)
        interval = "&mdash;"
        if pr is not None:
            lo, hi = pr["interval_95"]
            interval = (
                f"[{'open' if lo is None else _fmt(lo)}, {'open' if hi is None else _fmt(hi)}]"
            )
        post = posterior.get(name)
        post_s = (
            "&mdash;"
            if post is None
            else f"{_fmt(post.get('mean'))} &plusmn; {_fmt(post.get('sd'))}"
        )
        rows.append(
            [
                f"<code>{html.escape(name)}</code>",
                _fmt(v, 6),
                _fmt(e, 3),
                "&mdash;" if rel is None else f"{rel:.2%}",
                interval,
                post_s,
            ]
        )
    return _table(
        [
            "parameter",
            "fitted",
            "std. error (Gauss-Newton)",
            "relative",
            "95 % profile interval",
            "posterior mean &plusmn; sd",
        ],
        rows,
    )


def _correlation(doc: dict) -> str:
    names = doc["correlation"]["parameters"]
    matrix = doc["correlation"]["matrix"]
    rows = []
    for i, (name, row) in enumerate(zip(names, matrix, strict=True)):
        cells = [f"<code>{html.escape(name)}</code>"]
        for j, v in enumerate(row):
            if v is None:
                cells.append("&mdash;")
                continue
            if i == j:  # a parameter's correlation with itself: 1 by definition, not news
                cells.append(f"{v:+.3f}")
                continue
            strong = abs(v) > _HIGHLIGHT
            shade = int(255 - 120 * min(abs(v), 1.0))
            colour = f"rgb(255,{shade},{shade})" if v > 0 else f"rgb({shade},{shade},255)"
            style = f' style="background:{colour};{"font-weight:bold" if strong else ""}"'
            cells.append(f"<span{style}>{v:+.3f}</span>")
        rows.append(cells)
    return _table([""] + [f"<code>{html.escape(n)}</code>" for n in names], rows)


def _outliers(doc: dict) -> str:
    found = doc.get("outliers") or []
    if not found:
        return "<p>No sample lies beyond the outlier threshold.</p>"
    rows = [
        [
            html.escape(o["reference"]),
            _fmt(o["t"], 6),
            o["channel"],
            f"{_fmt(o['data'], 6)} {o['unit']}",
            f"{_fmt(o['model'], 6)} {o['unit']}",
            f"{o['z']:+.1f}",
        ]
        for o in found[:50]
    ]
    more = f"<p>({len(found) - 50} more in fit.json)</p>" if len(found) > 50 else ""
    return _table(["reference", "t [s]", "channel", "data", "model", "z [robust sd]"], rows) + more


def _jumps(doc: dict) -> str:
    found = doc.get("jump_samples") or []
    if not found:
        return ""
    rows = [
        [
            html.escape(e["reference"]),
            _fmt(e["t"], 8),
            ", ".join(e["channels"]),
            html.escape(e["treatment"]),
        ]
        for e in found
    ]
    return "<h2>Samples on a plan jump</h2>" + _table(
        ["reference", "t [s]", "channels", "treatment"], rows
    )


def _multistart(doc: dict) -> str:
    ms = doc.get("multistart")
    if not ms:
        return ""
    rows = [
        [
            str(i + 1),
            _fmt(o["loss"], 6),
            f"{o['starts']} ({o['converged']} converged)",
            ", ".join(f"{html.escape(k)} = {_fmt(v)}" for k, v in o["parameters"].items()),
        ]
        for i, o in enumerate(ms["optima"])
    ]
    return (
        f"<h2>Multi-start</h2><p>{ms['starts']} starting points; {ms['reached_best']} reached "
        f"the best optimum; {ms['failed']} failed.</p>"
        + _table(["optimum", "loss", "starts", "parameters"], rows)
    )


def _failures(doc: dict) -> str:
    errors = doc.get("analysis_errors") or {}
    if not errors:
        return ""
    items = "".join(
        f"<li><b>{html.escape(k)}</b>: {html.escape(str(v))}</li>" for k, v in errors.items()
    )
    return (
        '<h2 class="failed">Analyses that failed</h2><p>The fit and every other result are '
        "written; these are left out (<code>analysis_errors</code> in fit.json):</p>"
        f"<ul>{items}</ul>"
    )


def _pending(doc: dict) -> str:
    """A note while the profiles are still running (the page is written again with them)."""
    pending = doc.get("profiles_pending") or []
    if not pending:
        return ""
    names = ", ".join(f"<code>{html.escape(str(n))}</code>" for n in pending)
    return (
        f'<p class="pending">The profiles of {names} are still being computed: this page '
        "is written again with them when they finish (a run stopped before then keeps "
        "the fit, without them).</p>"
    )


def write_report(doc: dict, figures: list[str]) -> str:
    """The HTML page of a ``fit.json`` document ``doc`` (with ``fitted_values``, see
    `report_document`) and the figure files beside it."""
    verdict = "converged" if doc["converged"] else "NOT converged"
    settings = doc["settings"]
    warn = "".join(f"<li>{html.escape(w)}</li>" for w in doc["warnings"]) or (
        "<li>Every fitted parameter is determined by the data: no warnings.</li>"
    )
    figs = "".join(
        f'<figure><img src="{html.escape(f)}" alt="{html.escape(f)}">'
        f"<figcaption>{html.escape(f)}</figcaption></figure>"
        for f in figures
    )
    rms_rows = [
        [html.escape(ref), c, _fmt(doc["rms_before"][ref][c]), _fmt(v)]
        for ref, chans in doc["rms_after"].items()
        for c, v in chans.items()
    ]
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>mole_jax calibration: {html.escape(str(doc.get("study", "")))}</title>
<style>
body {{ font-family: system-ui, sans-serif; max-width: 1200px; margin: 2em auto; color: #222; }}
table {{ border-collapse: collapse; margin: 0.5em 0 1.5em; font-size: 0.92em; }}
th, td {{ border: 1px solid #ccc; padding: 3px 8px; text-align: right; }}
th {{ background: #f2f2f2; }} td:first-child {{ text-align: left; }}
.verdict {{ font-size: 1.2em; font-weight: bold; color: {"#176" if doc["converged"] else "#a22"}; }}
.failed {{ color: #a22; }}
img {{ max-width: 100%; }} figure {{ margin: 1em 0; }} code {{ font-size: 0.95em; }}
</style></head><body>
<h1>Calibration: {html.escape(str(doc.get("study", "")))}</h1>
<p class="verdict">{verdict}: {html.escape(doc["stop_reason"])}</p>
<p>Optimizer <code>{html.escape(str(settings.get("optimizer")))}</code>, loss
<code>{html.escape(str(settings.get("loss")))}</code>{", robust" if settings.get("robust") else ""};
loss {_fmt(doc["loss_initial"])} &rarr; {_fmt(doc["loss_final"])} in {doc["steps"]} steps
({doc["evaluations"]} evaluations), {doc["wall_time_s"]:.1f} s wall. Gauss-Newton decrement
{_fmt(doc["gauss_newton_decrement"], 3)} (below 0.1 %: no Gauss-Newton step would still
lower the loss). Units: {html.escape(doc["units"])}.</p>
{_failures(doc)}{_pending(doc)}
<h2>Parameters</h2>
{_parameters(doc)}
<h2>What the data determine, and what they cannot</h2>
<ul>{warn}</ul>
<h2>Correlation matrix</h2>
{_correlation(doc)}
<h2>RMS residual before and after the fit (channel units)</h2>
{_table(["reference", "channel", "before", "after"], rms_rows)}
<h2>Outliers</h2>
<p>Samples beyond {_fmt(settings.get("outlier_threshold"))} robust standard deviations
(median absolute deviation of the residuals, per reference and channel).</p>
{_outliers(doc)}
{_jumps(doc)}
{_multistart(doc)}
<h2>Figures</h2>
{figs}
</body></html>
"""


def report_document(doc: dict, result) -> dict:
    """``doc`` with ``fitted_values`` (value and standard error per free component), which
    the report reads."""
    rows = zip(result.names, result.values, result.errors, strict=True)
    values = {n: {"value": float(v), "std_error": e} for n, v, e in rows}
    return {**doc, "fitted_values": values}
