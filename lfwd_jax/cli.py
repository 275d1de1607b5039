"""Command line: ``lfwd simulate SCENARIO.toml -o OUT.csv [--json SUMMARY.json] [--plot FIG.png]`` and
``lfwd montecarlo SCENARIO.toml --samples N [--seed S] -o SAMPLES.csv [--json SUMMARY.json] [--plot FIG.png]
[--resume] [--chunk-size C] [-q]``.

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


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage block
        sys.stderr.write(f"lfwd: error: {message} (see lfwd --help)\n")
        raise SystemExit(EXIT_INPUT)


def _check_output(option: str, path: str | None, suffixes: tuple) -> None:
    if path is None:
        return
    p = Path(path)
    if p.suffix.lower() not in suffixes:
        raise ParameterError(option, f"must end in {' or '.join(suffixes)}, got {path!r}")
    if p.is_dir():
        raise ParameterError(option, f"is a directory: {path}")
    from ._io import missing_parents

    missing = missing_parents(p)
    existing = (missing[0] if missing else p.absolute()).parent
    if not existing.is_dir():
        raise ParameterError(option, f"cannot create a file below {existing}: it is not a directory")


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
    if not args.quiet:
        print(result.summary())
    return 0


def _positive_int(option):
    def parse(text):
        try:
            v = int(text)
        except ValueError:
            raise ParameterError(option, f"must be an integer >= 1, got {text!r}") from None
        if v < 1:
            raise ParameterError(option, f"must be an integer >= 1, got {v}")
        return v

    return parse


def cmd_montecarlo(args) -> int:
    from . import scenario as sc
    from .montecarlo import run_to_files, study

    _check_output("-o/--output", args.output, (".csv",))
    _check_output("--json", args.json, (".json",))
    _check_output("--plot", args.plot, (".png", ".pdf", ".svg"))
    _check_output("--tornado", args.tornado, (".png", ".pdf", ".svg"))
    samples = None if args.samples is None else _positive_int("--samples")(args.samples)
    chunk = None if args.chunk_size is None else _positive_int("--chunk-size")(args.chunk_size)
    seed = None
    if args.seed is not None:
        try:
            seed = int(args.seed)
        except ValueError:
            raise ParameterError("--seed", f"must be an integer >= 0, got {args.seed!r}") from None
        if seed < 0:
            raise ParameterError("--seed", f"must be an integer >= 0, got {seed}")
    elast = 0
    if args.elasticities is not None:
        elast = _positive_int("--elasticities")(args.elasticities)
    scen = sc.load(args.scenario)
    st = study(scen, samples=samples, seed=seed, chunk_size=chunk)
    progress = not args.quiet and sys.stderr.isatty()
    res = run_to_files(st, args.output, json_path=args.json, plot_path=args.plot, resume=args.resume,
                          progress=progress, elasticity_samples=elast, tornado_path=args.tornado)
    if not args.quiet:
        print(res.summary())
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="lfwd", description="Simulate the dynamic load plate test (Light Falling Weight Device).")
    sub = p.add_subparsers(dest="command", parser_class=_Parser)
    s = sub.add_parser("simulate", help="simulate a scenario (TOML, SI units) and write the time series as CSV")
    s.add_argument("scenario", help="scenario TOML file")
    s.add_argument("-o", "--output", required=True, help="output CSV of the time series (missing directories are created)")
    s.add_argument("--json", help="write the evaluation summary as JSON")
    s.add_argument("--plot", help="write a figure (.png, .pdf or .svg)")
    s.add_argument("-q", "--quiet", action="store_true", help="do not print the summary table")
    s.set_defaults(func=cmd_simulate)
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
    m.add_argument("-q", "--quiet", action="store_true", help="no progress bar and no summary")
    m.set_defaults(func=cmd_montecarlo)
    return p


def _enable_compilation_cache() -> None:
    """Reuse compiled programs across command-line runs (JAX's persistent cache).

    The cache lives in $LFWD_CACHE_DIR, else $XDG_CACHE_HOME/lfwd_jax, else ~/.cache/lfwd_jax; set
    LFWD_CACHE_DIR to an empty string to switch it off.
    """
    import os

    base = os.environ.get("LFWD_CACHE_DIR")
    if base is None:
        base = os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "lfwd_jax")
    if not base:
        return
    try:
        os.makedirs(base, exist_ok=True)
        import jax

        jax.config.update("jax_compilation_cache_dir", base)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    except Exception:  # noqa: BLE001 - a cache that cannot be set up only costs time
        return


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_INPUT
    _enable_compilation_cache()
    try:
        return args.func(args)
    except LFWDError as e:
        sys.stderr.write(f"lfwd: error: {e}\n")
        return EXIT_INPUT
    except OSError as e:  # writing the outputs failed (permissions, disk full): no traceback either
        where = f"{e.filename}: " if e.filename else ""
        sys.stderr.write(f"lfwd: error: {where}{e.strerror or e}\n")
        return 1
    except KeyboardInterrupt:
        sys.stderr.write("lfwd: interrupted\n")
        return 130


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
