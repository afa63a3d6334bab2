"""``mole-jax sweep SWEEP.toml [--out DIR] [--force] [--quiet] [--resume] [--summaries-only]
[--netcdf/--no-netcdf] [--no-fsync]``: a batched sweep, streamed to a zarr store;
``mole-jax sweep --verify DIR``: check a sweep's store."""

import argparse
import pathlib
import sys

from ._output import add_output_arguments, resolve_output

_HELP = """\
Run a parametric sweep: every member in one batched, jitted computation (chunked, and
sharded over all JAX devices). SWEEP.toml is a run configuration (docs/configuration.md;
inline tables, or base = "run.toml" relative to the sweep file, inline tables overriding
it) plus a [sweep] table:

    [sweep]
    mode = "grid"                          # "grid" (Cartesian product) | "zip" (aligned)
    "plan.radius" = [30.0, 100.0, 300.0]   # dotted key -> list of values
    "robot.a_over_b" = [0.25, 1.0, 4.0]
    # "soil.k1" = [[1.0, 100.0, 1.0]]      # list keys take a list of lists
    # num_save = 201                       # saved states per member (all members alike)
    # chunk_size = 256                     # members per compiled batch
    # summaries_only = false                # true: per-member summaries, no trajectories

Members that last different times save at t = progress * duration (progress 0..1), so
all share the progress axis; t, the planned arc length s_ref and planned depth x_ref are
variables on it. Writes into --out: sweep.zarr (zarr v3, written chunk by chunk as the
sweep runs, so memory holds a chunk or two; --resume after a crash runs only the chunks
not yet in it), sweep.nc (the same xarray Dataset: one dimension per swept key, plus
progress; for datasets under 200 MB unless --netcdf/--no-netcdf), summary.csv (one
row per member: its swept values, then final_x, final_y, final_theta, max_Rc_over_R,
max_F_over_P, rms_error, max_P, work, status, ...), sweep_depth.png (Rc/R and F/P
against depth per member) and sweep_metrics.png (metrics against the swept values; the
plots with trajectories under 200 MB). A member whose solver fails does not fail the
others; its status says why, every metric of it is blank in summary.csv (NaN in sweep.nc
and sweep.zarr; only duration, path_length and num_steps are kept) and the plots leave it
out. Exit status: 0 if every member succeeded, 5 if some failed, 3 if all failed (the
files are written all the same, and stderr names the first failed members); 2 for bad
input, or an output another run is writing (one writer per folder: a lock file
DIR.lock beside it, held for the whole run, --resume included).

Each chunk's files are synced to disk before the chunk is marked done, and a checksum
(size and CRC-32) of each is recorded with the mark: --resume verifies every chunk marked
done and runs again any that fail (a file cut short, altered or missing). --verify DIR
checks a store without running anything (DIR: an output folder, or its sweep.zarr) and
lists the chunks done, missing and corrupt, with the members they hold; its exit status
is 0 if every chunk is done and verified, 1 if any is missing or corrupt (--resume redoes
them), 2 if DIR holds no sweep store.
"""

#: Exit status of ``--verify`` for a store with chunks missing or corrupt (0: clean; 2, as
#: for any bad input: no sweep store there).
VERIFY_FAILED = 1
#: Exit statuses of a sweep some of whose members failed, and of one all of whose members
#: failed (as a failed ``simulate``); their files are written all the same.
SOME_FAILED = 5
ALL_FAILED = 3
#: Members' plan warnings shown after the sweep (the rest are in sweep.nc).
_SHOWN_WARNINGS = 3
#: ``sweep.nc`` is written (and the dataset loaded for the plots) below this size, bytes.
_NETCDF_AUTO_BYTES = 200 * 10**6
#: Members are validated as arrays, quickly: the phase is shown from this many.
_SHOW_VALIDATION = 200


def add_parser(sub) -> None:
    p = sub.add_parser(
        "sweep",
        help="run a parametric sweep (batched with vmap) from a sweep file",
        description=_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "sweep_file",
        type=pathlib.Path,
        nargs="?",
        metavar="SWEEP.toml",
        help="run configuration plus a [sweep] table (not with --verify)",
    )
    add_output_arguments(p)
    _add_store_arguments(p)
    _add_dask_arguments(p)
    p.set_defaults(func=run)


def _add_store_arguments(p) -> None:
    """The options of the zarr store: streamed, resumable, summaries only, verified."""
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the sweep an interrupted run left in --out DIR (DIR/sweep.zarr): run "
        "only its chunks not yet written, and again those that fail verification against "
        "their checksums; refused if DIR's store is another sweep's",
    )
    p.add_argument(
        "--summaries-only",
        action="store_true",
        help="keep per-member summaries only (final_x, max_F_over_P, ..., status), no "
        "trajectories: for very large sweeps (also [sweep] summaries_only = true)",
    )
    p.add_argument(
        "--verify",
        type=pathlib.Path,
        metavar="DIR",
        help="check the sweep store in DIR (an output folder, or its sweep.zarr) against "
        "its checksums, run nothing, and list the chunks done, missing and corrupt and "
        f"their members; exit status 0 if all are done and verified, {VERIFY_FAILED} if "
        "not, 2 if DIR holds no store",
    )
    p.add_argument(
        "--no-fsync",
        dest="fsync",
        action="store_false",
        help="do not sync each chunk's files to disk before marking it done: faster, but "
        "a power loss or system crash may then lose chunks (--resume finds and redoes "
        "them); a killed process loses none either way",
    )
    p.add_argument(
        "--netcdf",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="also write sweep.nc (default: when the dataset is under "
        f"{_NETCDF_AUTO_BYTES // 10**6} MB)",
    )


def _add_dask_arguments(p) -> None:
    """Beyond one process: the chunks as Dask tasks (dask is imported only with these)."""
    dask = p.add_mutually_exclusive_group()
    dask.add_argument(
        "--workers",
        type=_positive_int,
        metavar="N",
        help="run the chunks on a local Dask cluster of N worker processes (needs "
        "pip install 'mole_jax[distributed]')",
    )
    dask.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run the chunks on a running Dask scheduler, e.g. tls://HOST:8786 with "
        "--tls-ca-file/--tls-cert/--tls-key (dask scheduler + dask worker, or "
        "dask-jobqueue on SLURM); --out must be on a file system the workers share. A "
        "plain tcp:// scheduler runs code from anyone who can reach its port: off "
        "loopback, it gets a warning",
    )
    tls = p.add_argument_group(
        "TLS for Dask",
        "Without these, a tls:// scheduler uses Dask's own configuration (distributed.comm.tls).",
    )
    tls.add_argument(
        "--tls-ca-file",
        type=pathlib.Path,
        metavar="FILE",
        help="with --scheduler tls://...: the CA certificate that signed the scheduler's "
        "and workers' certificates (PEM)",
    )
    tls.add_argument(
        "--tls-cert",
        type=pathlib.Path,
        metavar="FILE",
        help="with --scheduler tls://...: this client's certificate (PEM), signed by that CA",
    )
    tls.add_argument(
        "--tls-key",
        type=pathlib.Path,
        metavar="FILE",
        help="with --scheduler tls://...: this client's private key (PEM), unless it is in "
        "--tls-cert",
    )
    tls.add_argument(
        "--tls",
        action="store_true",
        help="with --workers N: the local cluster talks TLS, with temporary certificates "
        "made for this run (other users of this machine cannot join it)",
    )


def _positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}")
    return n


def run(args) -> int:
    from .._io import OutputError
    from .._progress import QuietProgressMeter
    from .._sweep import STORE_NAME, load_sweep, prepare
    from .._sweep._sweep import preload_zarr

    if args.verify is not None:
        return verify(args.verify, quiet=args.quiet)
    if args.sweep_file is None:
        raise OutputError("sweep: give a sweep file (SWEEP.toml), or --verify DIR")
    options = _dask_options(args)  # bad TLS options: refused before any work
    preload_zarr()  # the store's library, while the sweep file is read and validated

    output = _output(args)
    meter = output.meter
    spec = load_sweep(args.sweep_file)
    # Resuming without asking either way: as the store was made.
    asked = args.summaries_only or spec.summaries_only
    summaries_only = True if asked else (None if args.resume else False)
    validating = meter if spec.size >= _SHOW_VALIDATION else QuietProgressMeter()
    with validating.phase(f"validating {spec.size} members of {args.sweep_file}"):
        sw = prepare(spec)
    if not args.quiet:
        mb = sw.bytes_per_member / 1e6
        saved = "summaries only" if asked else f"{mb:.3g} MB of saved arrays per member"
        print(
            f"sweep: {sw.size} members ({spec.mode}: {', '.join(spec.axes)}), "
            f"{sw.num_save} saved states each, {sw.num_chunks} chunk(s) of {sw.chunk_size} "
            f"on {len(sw.devices)} device(s); {saved}"
        )
    store = output.path / STORE_NAME
    output.path.mkdir(parents=True, exist_ok=True)
    result = _run_to_store(args, sw, store, meter, summaries_only, options)
    netcdf, written = _write_files(args, sw, result, output)
    failed = _print_report(sw, result, output, written)
    _print_warnings(result, "sweep.nc" if netcdf else STORE_NAME)
    if failed:
        return _report_failed(result, failed)
    return 0


def _run_to_store(args, sw, store, meter, summaries_only, options):
    """`Sweep.run_to_store` from the options; its errors about the store being resumed
    or the scheduler in the options' terms."""
    from .._sweep import SweepError
    from .._sweep._distributed import UnreachableScheduler
    from .._sweep._store import StoreError

    try:
        return sw.run_to_store(
            store,
            meter,
            resume=args.resume,
            summaries_only=summaries_only,
            fsync=args.fsync,
            lock=False,  # the output folder's lock covers its store
            **options,
        )
    except UnreachableScheduler as e:
        hint = (
            "check the certificates (--tls-ca-file, --tls-cert, --tls-key, or Dask's "
            "distributed.comm.tls configuration): they must be signed by the CA the "
            "scheduler trusts"
            if e.tls
            else "start one with 'dask scheduler' and give its address, e.g. --scheduler "
            "tls://HOST:8786 (or tcp:// on a trusted network)"
        )
        raise SweepError(e.prefix() + hint) from None
    except StoreError as e:
        if not args.resume:
            raise
        again = "; run without --resume (with --force) to start again" if e.restart else ""
        raise StoreError(f"--resume: {e}{again}") from None


def _output(args):
    """The output folder, checked and locked (`resolve_output`); resuming, the folder of
    the store being resumed (not empty, by design: locked for the whole run, so a second
    --resume of the same store is refused)."""
    from .._io import OutputError
    from .._sweep import STORE_NAME

    if not args.resume:
        return resolve_output(args, "sweep")
    output = resolve_output(
        argparse.Namespace(**{**vars(args), "force": True}),
        "sweep",
        what=f"--resume: the sweep store in {args.out}",
    )
    if not (output.path / STORE_NAME / "zarr.json").is_file():
        raise OutputError(
            f"--resume: {output.path} has no sweep store ({STORE_NAME}) to resume; run "
            "without --resume to start the sweep"
        )
    return output


def _write_files(args, sw, result, output) -> tuple[bool, list[str]]:
    """``summary.csv``, and where the dataset is small or asked for, ``sweep.nc`` and the
    plots, staged into the output folder. Returns whether ``sweep.nc`` was written, and
    the names written."""
    from .._sweep import STORE_NAME, dataset_bytes, write_netcdf
    from .._sweep._plots import plot_sweep

    summaries_only = result.summaries_only
    small = dataset_bytes(sw, summaries_only) < _NETCDF_AUTO_BYTES
    netcdf = small if args.netcdf is None else args.netcdf
    written = [STORE_NAME]
    with output.stage() as stage:
        # The dataset (and xarray, slow to import) only where a file needs it:
        # summary.csv is written from the store's per-member variables.
        if small or netcdf:
            ds = result.dataset()
            if small:
                ds = ds.load()  # the plots read members one by one: from memory
            if netcdf:
                engine = write_netcdf(ds, stage / "sweep.nc")
                written.append(f"sweep.nc [{engine}]")
        result.write_summary_csv(stage / "summary.csv")
        written.append("summary.csv")
        if not summaries_only and small:
            written.extend(plot_sweep(ds, stage))

    return netcdf, written


def _print_report(sw, result, output, written: list[str]) -> int:
    """What was written, and the run's members, failures, times and memory, on stdout;
    returns the number of failed members."""
    import json

    attrs = result.attrs
    failed = int(attrs["num_failed"])
    mem = json.loads(attrs["memory"])
    timing = json.loads(attrs["timing"])
    print(f"wrote {output.path}/ ({', '.join(written)})")
    resumed = timing.get("resumed_chunks", 0)
    parts = [f"{sw.prepare_s:.2f} s prepare"]
    if "compile_s" in timing:  # on Dask, each worker compiles within the run
        parts.append(f"{timing['compile_s']:.2f} s compile")
    writing = f" ({timing['write_s']:.2f} s of writing overlapped)" if "write_s" in timing else ""
    parts.append(f"{timing.get('run_s', 0.0):.2f} s run{writing}")
    print(
        f"  {sw.size} members, {failed} failed; {' + '.join(parts)}; "
        f"{mem['bytes_per_member'] / 1e3:.1f} kB saved per member"
        + (
            f", XLA peak ~{mem['xla_peak_bytes_per_member'] / 1e3:.1f} kB per member"
            if mem.get("xla_peak_bytes_per_member")
            else ""
        )
        + (f"; {resumed} chunk(s) were already in the store" if resumed else "")
        + (
            f"; {timing['redone_chunks']} chunk(s) failed verification and were run again"
            if timing.get("redone_chunks")
            else ""
        )
    )
    return failed


def _report_failed(result, failed: int) -> int:
    """``mole-jax sweep: N of M members failed ...`` on stderr, with the first few failed
    members and their statuses; the exit status (`SOME_FAILED` or `ALL_FAILED`)."""
    from .._sweep import coordinate

    status = [str(s) for s in result.read("status")]
    hit = [i for i, s in enumerate(status) if s != "ok"]
    spec = result.sweep.spec
    columns = spec.columns()
    values = {k: coordinate(columns[k]) for k in spec.axes}
    code = ALL_FAILED if failed == len(status) else SOME_FAILED
    what = f"all {failed} members" if code == ALL_FAILED else f"{failed} of {len(status)} members"
    print(
        f"mole-jax sweep: {what} failed (exit status {code}); their status says why, and "
        "their metrics are blank in summary.csv, NaN in the datasets and not drawn"
        + (f"; the first {_SHOWN_WARNINGS}:" if len(hit) > _SHOWN_WARNINGS else ":"),
        file=sys.stderr,
    )
    for i in hit[:_SHOWN_WARNINGS]:
        print(f"  member {i} ({_member_label(values, i)}): {status[i]}", file=sys.stderr)
    return code


def _dask_options(args) -> dict:
    """``workers``, ``scheduler`` and ``security`` for `Sweep.run_to_store` from the
    options; `SweepError` for TLS options that do not fit, and the warning for a plain
    scheduler off loopback on stderr."""
    from .._sweep import SweepError
    from .._sweep._distributed import exposure

    files = [args.tls_ca_file, args.tls_cert, args.tls_key]
    options = {}
    if args.workers is not None:
        options["workers"] = args.workers
        if any(f is not None for f in files):
            raise SweepError(
                "sweep: --tls-ca-file, --tls-cert and --tls-key are for --scheduler; a local "
                "cluster (--workers) uses temporary certificates with --tls"
            )
        if args.tls:
            options["security"] = True
    elif args.scheduler is not None:
        options["scheduler"] = args.scheduler
        if args.tls:
            raise SweepError(
                "sweep: --tls (temporary certificates) is for --workers; a --scheduler "
                "tls://... takes --tls-ca-file, --tls-cert and --tls-key"
            )
        secure = args.scheduler.lower().startswith("tls://")
        if any(f is not None for f in files):
            if not secure:
                raise SweepError(
                    f"sweep: --tls-ca-file, --tls-cert and --tls-key need a tls:// scheduler "
                    f"address, not {args.scheduler}"
                )
            options["security"] = _tls_files(*files)
        warning = exposure(args.scheduler)
        if warning:
            print(f"warning: --scheduler {warning}", file=sys.stderr)
    elif args.tls or any(f is not None for f in files):
        raise SweepError("sweep: the TLS options are for --workers (--tls) or --scheduler")
    return options


def _tls_files(ca_file=None, cert=None, key=None) -> dict:
    """A client's TLS credentials from files: the CA that signed the scheduler's and
    workers' certificates, and this client's certificate and key (the key may be in the
    certificate file), from --tls-ca-file, --tls-cert and --tls-key, as
    `distributed.security.Security` arguments. Raises `SweepError` for a file that is not
    there, before any work."""
    from .._sweep import SweepError

    given = {"tls_ca_file": ca_file, "tls_client_cert": cert, "tls_client_key": key}
    names = {
        "tls_ca_file": "--tls-ca-file",
        "tls_client_cert": "--tls-cert",
        "tls_client_key": "--tls-key",
    }
    for k, path in given.items():
        if path is not None and not pathlib.Path(path).is_file():
            raise SweepError(f"sweep: {names[k]} {path}: no such file")
    if ca_file is None or cert is None:
        raise SweepError(
            "sweep: a tls:// scheduler needs the CA certificate (--tls-ca-file) and this "
            "client's certificate (--tls-cert, and --tls-key unless the key is in it)"
        )
    return {k: str(v) for k, v in given.items() if v is not None}


def verify(folder: pathlib.Path, quiet: bool = False) -> int:
    """``--verify DIR``: report the state of the store in ``folder`` (an output folder or
    the store itself) on stdout; 0 if every chunk is done and verified, `VERIFY_FAILED`
    if not. `StoreError` (exit status 2) if it holds no sweep store."""
    import numpy as np

    from .._sweep import STORE_NAME, StoreError, verify_store

    path = folder / STORE_NAME if (folder / STORE_NAME).is_dir() else folder
    if not (path / "zarr.json").is_file():
        raise StoreError(f"--verify: {folder} holds no sweep store ({STORE_NAME})")
    check = verify_store(path)
    members = int(np.count_nonzero(check.rows >= 0))
    print(
        f"{path}: {check.num_chunks} chunk(s) of {check.chunk_size} members, {members} "
        "members; CRC-32 checksums"
    )
    print(
        f"  {len(check.verified)} done and verified, {len(check.missing)} missing, "
        f"{len(check.corrupt)} corrupt"
    )
    if not quiet:
        for i, why in sorted(check.corrupt.items()):
            print(f"  corrupt: chunk {i} (members {_members(check.members([i]))}): {why}")
        if check.missing:
            held = _members(check.members(check.missing))
            print(f"  missing: chunk(s) {_listed(check.missing)} (members {held})")
    if check.clean:
        return 0
    bad = check.members([*check.missing, *check.corrupt])
    print(
        f"  {len(bad)} member(s) affected; mole-jax sweep SWEEP.toml --out {folder} --resume "
        "runs them"
    )
    return VERIFY_FAILED


def _listed(items, shown: int = 8) -> str:
    """``1, 4, 7, ... (20 in all)``: the first ``shown`` of ``items``."""
    items = [str(i) for i in items]
    more = f", ... ({len(items)} in all)" if len(items) > shown else ""
    return ", ".join(items[:shown]) + more


def _members(members) -> str:
    """Members as ranges: ``0-127, 256-300``, or the first few and a count."""
    members = sorted(int(m) for m in members)
    ranges, start = [], None
    for k, m in enumerate(members):
        if start is None:
            start = m
        if k + 1 == len(members) or members[k + 1] != m + 1:
            ranges.append(str(start) if start == m else f"{start}-{m}")
            start = None
    return _listed(ranges, shown=4)


def _member_label(values: dict, i: int) -> str:
    """``plan.radius = 100 m, robot.a_over_b = 0.5``: member ``i``'s swept values
    (``values``: swept key -> every member's value, `coordinate` form)."""
    from .._config import BY_NAME

    parts = []
    for k, col in values.items():
        v = col[i]
        v = v.item() if hasattr(v, "item") else v
        unit = BY_NAME[k].unit
        unit = f" {unit}" if unit and unit != "1" else ""
        parts.append(f"{k} = {v:.4g}{unit}" if isinstance(v, float) else f"{k} = {v}")
    return ", ".join(parts)


def _print_warnings(result, written: str) -> None:
    """``warning: N member(s) ...`` on stderr, with the first few members' warnings
    (``result``: the closed `SweepStore`; all of them are in ``written``, its file)."""
    from .._sweep import coordinate

    texts = [str(w) for w in result.read("warnings")]
    hit = [i for i, w in enumerate(texts) if w]
    if not hit:
        return
    spec = result.sweep.spec
    columns = spec.columns()
    values = {k: coordinate(columns[k]) for k in spec.axes}
    more = f"; the first {_SHOWN_WARNINGS}" if len(hit) > _SHOWN_WARNINGS else ""
    print(
        f"warning: {len(hit)} member(s) of {len(texts)} have plan warnings (all in "
        f"{written}, variable 'warnings'){more}:",
        file=sys.stderr,
    )
    for i in hit[:_SHOWN_WARNINGS]:
        print(f"  {_member_label(values, i)}: {texts[i]}", file=sys.stderr)
