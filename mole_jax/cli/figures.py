"""``mole-jax figures [--only FIG ...] [--out DIR] [--force] [--quiet]``: the paper's
figures, regenerated, and its claims checked."""

import argparse

from ._output import add_output_arguments, resolve_output

_HELP = """\
Regenerate the paper's Figures 8-12, 14-15 and 16-22 from the model, each figure's
cases run as one batched sweep (mole_jax.sweep). Writes into --out one PNG per figure
(axes with units; dimensionless quantities as in the paper: xbar = x/L_B,
tau_1 = t/t1) and figures.md: for each figure the paper's claim (Sections 3-4), what the
model gives (the deciding numbers) and whether it reproduces the claim; figures.json
holds the same, and the readings matrix: each claim's verdict under every reading of the
paper's ambiguities (soil memory x actuation x projection; docs/model.md). All readings
take about 7 minutes on two CPU cores (mostly compiling: each reading is a new
structure); --readings default about 1 minute.
"""

#: Arguments of this command that are not passed on to `mole_jax.paper.write_figures`.
_OWN = ("command", "func", "out", "force", "quiet", "only")


def add_parser(sub) -> None:
    p = sub.add_parser(
        "figures",
        help="regenerate the paper's figures 8-22 and check its claims (figures.md)",
        description=_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--only",
        nargs="+",
        metavar="FIG",
        help="only these figures (names: 8 9 10 11 12 14-15 16-17 18 19 20 21 22)",
    )
    p.add_argument(
        "--readings",
        choices=("all", "default"),
        default="all",
        help="run every reading of the paper's ambiguities (default) or only each figure's own",
    )
    add_output_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from .._errors import ConfigError
    from ..paper import FIGURES, write_figures

    only = args.only
    if only:
        bad = [f for f in only if f not in FIGURES]
        if bad:
            raise ConfigError(
                f"--only: unknown figure {bad[0]!r}; choose from {', '.join(FIGURES)}"
            )
    output = resolve_output(args, "figures")
    # The remaining options (--readings) go to write_figures by name.
    extra = {k: v for k, v in vars(args).items() if k not in _OWN}
    with output.stage(announce=False) as stage:
        results = write_figures(stage, only=only, progress=output.meter, **extra)

    n_find = sum(len(r.findings) for r in results)
    counts = {}
    for r in results:
        for f in r.findings:
            counts[f.verdict] = counts.get(f.verdict, 0) + 1
    summary = ", ".join(f"{v} {k}" for k, v in sorted(counts.items()))
    print(f"wrote {output.path}/ ({len(results)} figures, figures.md)")
    print(f"  {n_find} claims checked: {summary}")
    return 0
