"""``mole-jax figures [--out DIR]``."""

import argparse
import pathlib

_HELP = """\
Regenerate the paper's Figures 8-12, 14-15 and 16-22 from the model, each figure's
cases run as one batched sweep (mole_jax.sweep). Writes into --out one PNG per figure
(axes with units; dimensionless quantities as in the paper: xbar = x/L_B,
tau_1 = t/t1) and figures.md: for each figure the paper's claim (Sections 3-4), what the
model gives (the deciding numbers) and whether it reproduces the claim; figures.json
holds the same. Takes a few minutes on two CPU cores (about eight compilations).
"""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "figures",
        help="regenerate the paper's figures 8-22 and check its claims (figures.md)",
        description=_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--out",
        type=pathlib.Path,
        metavar="DIR",
        help="output folder (default: a new folder under ./mole-out/)",
    )
    p.add_argument(
        "--only",
        nargs="+",
        metavar="FIG",
        help="only these figures (names: 8 9 10 11 12 14-15 16-17 18 19 20 21 22)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def run(args) -> int:
    from ._config import ConfigError
    from ._figures import FIGURES, write_figures
    from ._io import atomic_dir, default_out_dir

    only = args.only
    if only:
        bad = [f for f in only if f not in FIGURES]
        if bad:
            raise ConfigError(
                f"--only: unknown figure {bad[0]!r}; choose from {', '.join(FIGURES)}"
            )
    out = args.out or default_out_dir("figures")
    with atomic_dir(out) as stage:
        results = write_figures(stage, only=only, quiet=args.quiet)
    n_find = sum(len(r.findings) for r in results)
    counts = {}
    for r in results:
        for f in r.findings:
            counts[f.verdict] = counts.get(f.verdict, 0) + 1
    summary = ", ".join(f"{v} {k}" for k, v in sorted(counts.items()))
    print(f"wrote {out}/ ({len(results)} figures, figures.md)")
    print(f"  {n_find} claims checked: {summary}")
    return 0
