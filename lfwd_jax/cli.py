"""Command line: ``lfwd simulate SCENARIO.toml -o OUT.csv [--json SUMMARY.json] [--plot FIG.png]`` and
``lfwd fit RECORD.csv [RECORD2.csv ...] --scenario SCENARIO.toml --fit E_dyn_l,E_dyn_u,K_p [--json OUT.json] [--plot FIG.png]``,
``lfwd demo [--out DIR]`` and ``lfwd montecarlo SCENARIO.toml --samples N [--seed S] -o SAMPLES.csv [--json SUMMARY.json] [--plot FIG.png]
[--resume] [--chunk-size C] [--series I,J] [--distributed] [-q]``.

A thin shell over the Python API. Bad input prints one line ``lfwd: error: <field>: <problem>`` to stderr
and exits with status 2, without a traceback and without writing any output file. Missing parent
directories of the outputs are created once the simulation has succeeded.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .errors import LFWDError, ParameterError

EXIT_INPUT = 2
EXIT_FAILED = 3  # a fit that did not converge, or records of a batch that failed


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage block
        sys.stderr.write(f"lfwd: error: {message} (see lfwd --help)\n")
        raise SystemExit(EXIT_INPUT)


def _check_distinct(*outputs) -> None:
    """Every output file (option, path or None) once: a later option naming an earlier one's file is an error."""
    seen = {}
    for option, path in outputs:
        if path is None:
            continue
        key = Path(path).resolve()
        if key in seen:
            raise ParameterError(option, f"is the same file as {seen[key]}: {path}")
        seen[key] = option


def _check_output(option: str, path: str | None, suffixes: tuple) -> None:
    if path is None:
        return
    p = Path(path)
    if p.suffix.lower() not in suffixes:
        raise ParameterError(option, f"must end in {' or '.join(suffixes)}, got {path!r}")
    if p.is_dir():
        raise ParameterError(option, f"is a directory: {path}")
    _check_creatable(option, p, "file")


def _check_creatable(option: str, path: Path, what: str) -> None:
    """Before anything is computed: can ``path`` (a file, or a folder's first file) be created? Its deepest
    existing parent must be a folder in which a file can be made (a read-only or special file system failed
    only after the simulation, naming no option); the missing parents are created when the outputs are."""
    import tempfile

    from ._io import missing_parents

    missing = missing_parents(path)
    folder = (missing[0] if missing else path.absolute()).parent
    if not folder.is_dir():
        raise ParameterError(option, f"cannot create a {what} below {folder}: it is not a directory")
    try:
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".lfwd-probe-"):
            pass
    except OSError as e:
        raise ParameterError(option, f"cannot write a file in {folder}: {e.strerror or e}") from None


def _check_folder(option: str, path: str | None) -> None:
    """An output folder may be missing (it is created) but must not be a file, and files must be creatable
    in it (or in its deepest existing parent)."""
    if path is None:
        return
    if Path(path).exists() and not Path(path).is_dir():
        raise ParameterError(option, f"exists and is not a directory: {path}")
    _check_creatable(option, Path(path) / "x", "folder")


def _report(result, quiet: bool) -> None:
    """The summary on stdout (its warning lines included), or with ``-q`` only the warnings, on stderr."""
    if not quiet:
        print(result.summary())
    else:
        for w in result.warnings:
            sys.stderr.write(f"lfwd: warning: {w}\n")


def cmd_simulate(args) -> int:
    from . import scenario as sc
    from ._io import commit_outputs

    _check_output("-o/--output", args.output, (".csv",))
    _check_output("--json", args.json, (".json",))
    _check_output("--plot", args.plot, (".png", ".pdf", ".svg"))
    scen = sc.load(args.scenario)
    result = scen.simulate()
    writers = [(args.output, result.write_csv_to)]
    if args.json:
        writers.append((args.json, result.write_json_to))
    if args.plot:
        from .plotting import figure_writer, plot_result

        writers.append((args.plot, figure_writer(plot_result(result), args.plot)))
    commit_outputs(writers)
    _report(result, args.quiet)
    return 0


def _fit_kwargs(args) -> dict:
    """Keyword arguments of inverse.fit from the options given on the command line (they override the
    scenario's [fit] section, which inverse.fit reads; anything given by neither keeps fit's default)."""
    from .errors import ParameterError

    given = dict(parameters=args.fit, channel=args.channel, window=args.window, starts=args.starts, drop=args.drop)
    kw = {k: v for k, v in given.items() if v is not None}
    if args.joint:
        if args.drop is not None:
            raise ParameterError("--drop", "cannot be given with --joint, which fits every drop of the record")
        kw["joint"] = True
    kw["driven"] = args.driven
    if args.no_band_limit:
        kw["band_limit"] = None
    elif args.band_limit is not None:
        parts = args.band_limit.split(",")
        try:
            kw["band_limit"] = tuple(float(x) for x in parts)
        except ValueError:
            raise ParameterError("--band-limit", f"must be LOW,HIGH in Hz, e.g. 8,100; got {args.band_limit!r}") from None
        if len(parts) != 2:
            raise ParameterError("--band-limit", f"must be LOW,HIGH in Hz, e.g. 8,100; got {args.band_limit!r}")
    if args.band_order is not None:
        if args.no_band_limit:
            raise ParameterError("--band-order", "cannot be given with --no-band-limit")
        try:
            kw["band_order"] = int(args.band_order)
        except ValueError:
            raise ParameterError("--band-order", f"must be an integer in [1, 8], got {args.band_order!r}") from None
    if args.scenario is None:
        from .inverse import DEFAULT_FIT

        model = DEFAULT_MODEL if args.model is None else args.model
        if model not in DEFAULT_FIT:
            raise ParameterError("--model", f"must be one of {', '.join(DEFAULT_FIT)}, got {model!r}")
        kw["soil"] = model
    elif args.model is not None:
        raise ParameterError("--model", "cannot be given with --scenario, whose [soil] section names the model")
    return kw


#: The soil model ``lfwd fit`` fits without a scenario.
DEFAULT_MODEL = "sawtooth+nearfield"

#: The command-line options of the fit's keyword arguments, as errors name them (inverse.option_names).
FIT_OPTIONS = dict(parameters="--fit", channel="--channel", drop="--drop", joint="--joint", band_limit="--band-limit",
                   band_order="--band-order",
                   window="--window", starts="--starts", driven="--driven", dt_max="fit.dt_max", soil="--scenario")


def cmd_fit(args) -> int:
    from . import inverse
    from . import scenario as sc
    from ._io import commit_outputs

    _check_output("--json", args.json, (".json",))
    _check_output("--plot", args.plot, (".png", ".pdf", ".svg"))
    _check_output("--summary", args.summary, (".csv",))
    _check_folder("--out-dir", args.out_dir)
    if args.plot and len(args.records) > 1:
        raise ParameterError("--plot", "needs a single record (use --out-dir for one figure per record)")
    # every output its own file, and none of them a record (a --summary naming a record replaced it)
    outputs = [("--json", args.json), ("--plot", args.plot), ("--summary", args.summary)]
    if args.out_dir:
        outputs += [("--out-dir", p) for p in _per_record_paths(args.out_dir, args.records)]
    _check_distinct(*outputs)
    records = {Path(r).resolve(): r for r in args.records}
    for option, path in outputs:
        if path is not None and Path(path).resolve() in records:
            raise ParameterError(option, f"is the record {records[Path(path).resolve()]}: it would be overwritten")
    scen = sc.load(args.scenario) if args.scenario else None
    kw = _fit_kwargs(args)
    single = len(args.records) == 1
    with inverse.option_names(FIT_OPTIONS):
        if single:
            res = inverse.fit(args.records[0], scen, **kw)
            batch = inverse.BatchResult([res.record], [res], [None])
        else:
            batch = inverse.fit_many(args.records, scen, progress=not args.quiet and sys.stderr.isatty(), **kw)
    writers = []
    if args.json:  # one record: its object; several: a list
        writers.append((args.json, res.write_json_to if single else (lambda tmp: _write_json_list(tmp, batch))))
    if args.plot:
        from .plotting import figure_writer

        writers.append((args.plot, figure_writer(res.plot(), args.plot)))
    if args.summary:
        writers.append((args.summary, batch.write_csv_to))
    if args.out_dir:
        writers += _per_record_writers(args.out_dir, batch)
    commit_outputs(writers)
    if not args.quiet:
        print(res.summary() if single else batch.summary())
    failed = [n for n, r in zip(batch.names, batch.results) if r is None or not r.converged]
    if single and failed:
        sys.stderr.write(f"lfwd: error: {res.record}: the fit failed ({res.message})\n")
        return EXIT_FAILED
    if failed:
        if not args.quiet:
            where = "see the summary above"
        elif args.summary or args.out_dir:
            where = "see the summary CSV"
        elif args.json:
            where = "see the JSON"
        else:
            where = "rerun without -q for the reasons"
        sys.stderr.write(f"lfwd: error: {len(failed)} of {len(batch.names)} records failed ({where})\n")
        return EXIT_FAILED
    return 0


def _record_doc(name, res, err) -> dict:
    if res is None:
        return {"record": name, "error": err, "converged": False}
    return {**res.summary_dict(), "record": name, "error": None}


def _write_json_list(tmp, batch) -> None:
    import json

    docs = [_record_doc(n, r, e) for n, r, e in zip(batch.names, batch.results, batch.errors)]
    with open(tmp, "w") as fh:
        json.dump(docs, fh, indent=2)
        fh.write("\n")


def _per_record_paths(out_dir, names) -> list:
    """The files of ``--out-dir``: ``summary.csv``, then one ``<record stem>.json`` per record (``_`` appended
    where two records share a stem)."""
    paths, used = [Path(out_dir) / "summary.csv"], set()
    for n in names:
        stem = Path(n).stem
        while stem in used:
            stem += "_"
        used.add(stem)
        paths.append(Path(out_dir) / f"{stem}.json")
    return paths


def _per_record_writers(out_dir, batch) -> list:
    import json

    paths = _per_record_paths(out_dir, batch.names)
    writers = [(paths[0], batch.write_csv_to)]
    for n, r, e, path in zip(batch.names, batch.results, batch.errors, paths[1:]):
        doc = _record_doc(n, r, e)

        def write(tmp, doc=doc):
            with open(tmp, "w") as fh:
                json.dump(doc, fh, indent=2)
                fh.write("\n")

        writers.append((path, write))
    return writers


def cmd_demo(args) -> int:
    from .demo import run_demo

    _check_folder("--out", args.out)
    run_demo(args.out, quiet=args.quiet)
    return 0


def _int_at_least(option, low: int, high: int | None = None):
    """A parser of an integer >= ``low`` (and <= ``high``) for ``option`` (one-line ParameterError otherwise)."""
    allowed = f"an integer >= {low}" if high is None else f"an integer in [{low}, {high}]"

    def parse(text):
        try:
            v = int(text)
        except ValueError:
            raise ParameterError(option, f"must be {allowed}, got {text!r}") from None
        if v < low or (high is not None and v > high):
            raise ParameterError(option, f"must be {allowed}, got {v}")
        return v

    return parse


def _positive_int(option):
    return _int_at_least(option, 1)


def _sample_indices(option, text) -> tuple:
    """Comma-separated sample indices (rows of the samples table, from 0), e.g. ``0,5,17``; their range is
    checked against the study by ``montecarlo.check_keep_series``."""
    try:
        return tuple(int(x) for x in text.split(","))
    except ValueError:
        raise ParameterError(option, f"must be comma-separated sample indices >= 0, e.g. 0,5,17; got {text!r}") from None


def _join_processes(args) -> None:
    """``--distributed`` (and ``--coordinator``/``--num-processes``/``--process-id``): join a run over several
    processes with ``jax.distributed.initialize``, before JAX starts. What is not given is detected by JAX
    from the cluster's environment (Slurm, Open MPI, ...; ``JAX_COORDINATOR_ADDRESS``)."""
    explicit = {"coordinator_address": args.coordinator, "num_processes": args.num_processes,
                "process_id": args.process_id}
    if not args.distributed and all(v is None for v in explicit.values()):
        return
    if args.num_processes is not None and args.process_id is not None and not args.process_id < args.num_processes:
        raise ParameterError("--process-id", f"must be in [0, {args.num_processes - 1}] (--num-processes "
                                             f"{args.num_processes}), got {args.process_id}")
    if args.coordinator is not None:
        host, _, port = args.coordinator.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ParameterError("--coordinator", f"must be HOST:PORT (port 1-65535), got {args.coordinator!r}")
    import jax

    try:
        jax.distributed.initialize(**{k: v for k, v in explicit.items() if v is not None})
    except (ValueError, TypeError, RuntimeError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ParameterError("--distributed", "could not join the processes' run (give --coordinator HOST:PORT, "
                                              f"--num-processes and --process-id where no cluster provides them): {first}") from None


def cmd_montecarlo(args) -> int:
    from . import scenario as sc
    from .montecarlo import MAX_SAMPLES, MAX_SEED, finished_chunks, parts_dir, run_to_files, series_dir_for, study

    if args.num_processes is not None:
        args.num_processes = _positive_int("--num-processes")(args.num_processes)
    if args.process_id is not None:
        args.process_id = _int_at_least("--process-id", 0)(args.process_id)
    _check_output("-o/--output", args.output, (".csv",))
    _check_output("--json", args.json, (".json",))
    _check_output("--plot", args.plot, (".png", ".pdf", ".svg"))
    _check_output("--tornado", args.tornado, (".png", ".pdf", ".svg"))
    _check_output("--elasticities-csv", args.elasticities_csv, (".csv",))
    outputs = [("-o/--output", args.output), ("--json", args.json), ("--plot", args.plot),
               ("--tornado", args.tornado), ("--elasticities-csv", args.elasticities_csv)]
    _check_distinct(*outputs)
    samples = None if args.samples is None else _int_at_least("--samples", 1, MAX_SAMPLES)(args.samples)
    chunk = None if args.chunk_size is None else _positive_int("--chunk-size")(args.chunk_size)
    seed = None if args.seed is None else _int_at_least("--seed", 0, MAX_SEED)(args.seed)
    elast = 0
    if args.elasticities is not None:
        elast = _positive_int("--elasticities")(args.elasticities)
    wrt = None
    if args.wrt is not None:
        if not (args.elasticities is not None or args.tornado or args.elasticities_csv):
            raise ParameterError("--wrt", "needs --elasticities, --tornado or --elasticities-csv (the elasticities it names)")
        wrt = "all" if args.wrt.strip() == "all" else tuple(x.strip() for x in args.wrt.split(","))
    keep = _sample_indices("--series", args.series) if args.series is not None else ()
    if args.series_dir is not None and not keep:
        raise ParameterError("--series-dir", "needs --series (the sample indices whose time series to write)")
    _check_folder("--series-dir", args.series_dir)
    series = Path(args.series_dir) if args.series_dir is not None else series_dir_for(args.output)
    # the series files must not overwrite another output, and nothing may lie in the run's chunk folder,
    # which is removed when the run is done
    _check_distinct(*outputs, *((f"--series {i}", series / f"sample_{i}.csv") for i in keep))
    parts = parts_dir(args.output).resolve()
    for option, path in outputs[1:] + ([("--series-dir", series)] if keep else []):
        if path is not None and parts in ((p := Path(path).resolve()), *p.parents):
            raise ParameterError(option, f"lies inside {parts_dir(args.output)}, the folder of the run's finished "
                                         "chunks, which is removed when the run is done")
    scen = sc.load(args.scenario)
    st = study(scen, samples=samples, seed=seed, chunk_size=chunk)
    if elast > st.samples:
        raise ParameterError("--elasticities", f"must be in [1, {st.samples}] (the study's samples), got {elast}")
    _join_processes(args)
    if args.resume and not args.quiet and not finished_chunks(parts_dir(args.output)):
        sys.stderr.write(f"lfwd: note: --resume found no finished chunks in {parts_dir(args.output)}: starting from "
                         "the first\n")
    progress = not args.quiet and sys.stderr.isatty()
    res = run_to_files(st, args.output, json_path=args.json, plot_path=args.plot, resume=args.resume,
                       progress=progress, elasticity_samples=elast, tornado_path=args.tornado,
                       keep_series=keep, series_dir=args.series_dir, elasticity_wrt=wrt,
                       elasticities_path=args.elasticities_csv)
    import jax

    _report(res, args.quiet or jax.process_index() > 0)  # process 0 of a run over several reports
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="lfwd", description="Simulate the dynamic load plate test (Light Falling Weight Device), "
                "back-calculate soil parameters from records, run Monte Carlo studies. Reference: docs/cli.md.",
                epilog="exit status: 0 success, 1 an output could not be written, 2 bad input, 3 a fit that did "
                "not converge or records of a batch that failed (lfwd fit)")
    from . import __version__

    p.add_argument("--version", action="version", version=f"lfwd_jax {__version__}")
    sub = p.add_subparsers(dest="command", parser_class=_Parser)
    s = sub.add_parser("simulate", help="simulate a scenario (TOML, SI units) and write the time series as CSV")
    s.add_argument("scenario", help="scenario TOML file")
    s.add_argument("-o", "--output", required=True, help="output CSV of the time series (missing directories are created)")
    s.add_argument("--json", help="write the evaluation summary as JSON")
    s.add_argument("--plot", help="write a figure (.png, .pdf or .svg)")
    s.add_argument("-q", "--quiet", action="store_true", help="do not print the summary table")
    s.set_defaults(func=cmd_simulate)

    f = sub.add_parser("fit", help="back-calculate soil parameters from record CSV files (plate acceleration etc.)")
    f.add_argument("records", nargs="+", help="record CSV file(s): time_s (or time_ms) and a channel column, in SI or the units of docs/records.md")
    f.add_argument("--scenario", help="scenario TOML: soil model, starting values and device (else --model)")
    f.add_argument("--model", help=f"soil model without a scenario (default {DEFAULT_MODEL}); starting values from the record")
    f.add_argument("--fit", help="comma-separated parameters to fit (default for sawtooth+nearfield: E_dyn_l,E_dyn_u,K_p)")
    f.add_argument("--channel", help="record column to fit (default plate_acceleration_m_s2)")
    f.add_argument("--drop", type=int, help="which drop of a multi-drop record (0-based; default 0)")
    f.add_argument("--joint", action="store_true", help="fit all drops of the record together")
    band = f.add_mutually_exclusive_group()
    band.add_argument("--band-limit", help="LOW,HIGH [Hz]: apply the device's band-limiting filter to the model (default: as the record's metadata says)")
    band.add_argument("--no-band-limit", action="store_true", help="do not filter the model, whatever the record says")
    f.add_argument("--band-order", help="Butterworth order (1-8) of each part of that filter (default: the record's "
                   "band_order metadata, else 2)")
    f.add_argument("--driven", action="store_true", help="load-driven mode: the record's buffer_force_N drives the plate; fit a motion channel")
    f.add_argument("--window", type=float, help="seconds fitted after the impact onset (default 0.04; 10 ms before it are kept)")
    f.add_argument("--starts", type=int, help="size of the multi-start design (default 24)")
    f.add_argument("--json", help="write the result as JSON (several records: a list)")
    f.add_argument("--plot", help="write the fit figure (.png, .pdf or .svg; one record)")
    f.add_argument("--summary", help="write a summary CSV, one row per record")
    f.add_argument("--out-dir", help="write one JSON per record and summary.csv into this directory")
    f.add_argument("-q", "--quiet", action="store_true", help="do not print the result")
    f.set_defaults(func=cmd_fit)

    d = sub.add_parser("demo", help="the whole story on built-in defaults: simulate, make a record, fit it, Monte Carlo, figures")
    d.add_argument("--out", default="lfwd_demo", help="folder for the figures and results (default ./lfwd_demo)")
    d.add_argument("-q", "--quiet", action="store_true", help="print only where the results went")
    d.set_defaults(func=cmd_demo)

    m = sub.add_parser("montecarlo", help="sample the scenario's [montecarlo] distributions and write one row per sample")
    m.add_argument("scenario", help="scenario TOML file with a [montecarlo] section")
    m.add_argument("--samples", help="number of samples (overrides montecarlo.samples)")
    m.add_argument("--seed", help="random seed (overrides montecarlo.seed)")
    m.add_argument("-o", "--output", required=True, help="output CSV, one row per sample")
    m.add_argument("--json", help="write the summary (percentiles, means, count, throughput) as JSON")
    m.add_argument("--plot", help="write histograms of the outputs (.png, .pdf or .svg)")
    m.add_argument("--resume", action="store_true", help="continue an interrupted run from OUTPUT.parts/")
    m.add_argument("--chunk-size", help="samples per chunk (overrides montecarlo.chunk_size)")
    m.add_argument("--elasticities", help="also compute d ln Evd / d ln theta for the first N samples")
    m.add_argument("--tornado", help="write a tornado plot of the elasticities (.png, .pdf or .svg)")
    m.add_argument("--elasticities-csv", help="write the per-sample elasticities (one row per sample: sample, then "
                   "dlnEvd_dln_<field>); computed for all samples unless --elasticities limits them")
    m.add_argument("--wrt", help="the fields of the elasticities: comma-separated (soil.K_p,device.drop_height), "
                   "or all (every positive device and soil field); default the varied ones")
    m.add_argument("--series", help="also write the full time series of these samples (comma-separated rows of "
                   "OUTPUT from 0, at most 100), one CSV each as written by lfwd simulate")
    m.add_argument("--series-dir", help="folder for the --series CSVs (default: OUTPUT's name with _series, beside it)")
    m.add_argument("--distributed", action="store_true", help="one of several processes (hosts) sharing the samples: "
                   "jax.distributed.initialize, the cluster's settings detected (Slurm, Open MPI, ...); process 0 "
                   "writes the outputs")
    m.add_argument("--coordinator", help="HOST:PORT of process 0 for --distributed where no cluster provides it")
    m.add_argument("--num-processes", help="number of processes for --distributed where no cluster provides it")
    m.add_argument("--process-id", help="this process's index (0 .. N-1) for --distributed where no cluster provides it")
    m.add_argument("-q", "--quiet", action="store_true", help="no progress bar and no summary")
    m.set_defaults(func=cmd_montecarlo)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_INPUT
    import matplotlib

    matplotlib.use("Agg")  # figures go to files only (a command line needs no screen)
    from .api import enable_compilation_cache

    enable_compilation_cache()
    try:
        return args.func(args)
    except LFWDError as e:
        sys.stderr.write(f"lfwd: error: {e}\n")
        return EXIT_INPUT
    except OSError as e:  # writing the outputs failed (permissions, disk full): no traceback either
        where = f"{e.filename}: " if e.filename else ""
        sys.stderr.write(f"lfwd: error: {where}{e.strerror or e}{_resume_hint(args)}\n")
        return 1
    except KeyboardInterrupt:
        sys.stderr.write(f"lfwd: interrupted{_resume_hint(args)}\n")
        return 130


def _resume_hint(args) -> str:
    """For an interrupted ``lfwd montecarlo``: where its finished chunks are and how to continue."""
    if getattr(args, "command", None) != "montecarlo":
        return ""
    from .montecarlo import finished_chunks, parts_dir

    parts = parts_dir(args.output)
    done = len(finished_chunks(parts))
    if not done:
        return ""
    return f"; {done} finished chunk{'s' if done > 1 else ''} kept in {parts}: rerun the same command with --resume"


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
