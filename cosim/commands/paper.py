"""``rnfc-cosim paper``: reproduce the paper's section 6 through the co-simulation master.

Builds the FMUs if they are missing or stale, co-simulates rho = 0.04, 0.08, 0.12 (and
0.15, and the ablation cases), and writes fig4_q1.png, fig5_q2.png, fig6_ise.png,
summary.md, summary.csv, conditioning.csv, traces/*.npz and manifest.json.
Exit status: 0 when every run completed; 1 when one did not (its files are written and
marked partial) or after Ctrl-C (the finished runs' traces and a manifest saying
"interrupted" are written); 2 for bad options, configuration or path, found before
anything is built or written.
"""
from __future__ import annotations

import argparse
import logging

from ..master.errors import SimulationError
from ._options import add_location_arguments, location_words, positive_float, worker_count

HELP = "reproduce the paper's experiment (Fig. 4-6, summary, ablation) through the master"

_log = logging.getLogger(__name__)


def configure(parser: argparse.ArgumentParser) -> None:
    from ..experiments.paper import PaperSettings

    defaults = PaperSettings()
    add_location_arguments(parser, defaults)
    parser.add_argument("--step-size", type=positive_float, default=defaults.step_size, metavar="S",
                        help=f"communication step h in s (default: {defaults.step_size:g})")
    parser.add_argument("--stop-time", type=positive_float, default=defaults.stop_time, metavar="S",
                        help=f"end time in s (default: {defaults.stop_time:g})")
    parser.add_argument("--rho", type=positive_float, nargs="+", default=list(defaults.rhos), metavar="RHO",
                        help="attenuation levels of the figures (default: 0.04 0.08 0.12)")
    parser.add_argument("--extra-rho", type=positive_float, nargs="*", default=list(defaults.extra_rhos),
                        metavar="RHO", help="further levels, in the summary only (default: 0.15; "
                                            "give the option without values for none)")
    parser.add_argument("--no-ablation", action="store_true", help="skip the ablation cases")
    parser.add_argument("--ablation-rho", type=positive_float, default=defaults.ablation_rho, metavar="RHO",
                        help=f"rho of the ablation cases (default: {defaults.ablation_rho:g})")
    parser.add_argument("--better-width", type=positive_float, default=defaults.better_width, metavar="W",
                        help=f"mf_width of the better-conditioned ablation case (default: {defaults.better_width:g})")
    parser.add_argument("--settle-time", type=float, default=defaults.settle_time, metavar="S",
                        help=f"max |e| is taken from this time on, in s (default: {defaults.settle_time:g})")
    parser.add_argument("--output-interval", type=positive_float, default=None, metavar="S",
                        help="recording interval in s, a multiple of h (default: every step)")
    parser.add_argument("--jobs", type=worker_count, default=defaults.jobs, metavar="N",
                        help=f"worker processes (default: {defaults.jobs})")


def _command(settings) -> list[str]:
    """The command line that reproduces `settings` (recorded in the outputs)."""
    words = location_words("paper", settings)
    words += ["--step-size", f"{settings.step_size:g}", "--stop-time", f"{settings.stop_time:g}",
              "--rho", *(f"{rho:g}" for rho in settings.rhos),
              "--extra-rho", *(f"{rho:g}" for rho in settings.extra_rhos)]
    if not settings.ablation:
        words.append("--no-ablation")
    else:
        words += ["--ablation-rho", f"{settings.ablation_rho:g}", "--better-width", f"{settings.better_width:g}"]
    words += ["--settle-time", f"{settings.settle_time:g}"]
    if settings.output_interval is not None:
        words += ["--output-interval", f"{settings.output_interval:g}"]
    words += ["--jobs", str(settings.jobs)]
    return words


def main(args: argparse.Namespace) -> int:
    import sys

    from ..experiments.paper import PaperSettings, check_paper_settings, run_paper
    from ..experiments.runner import check_paper_config
    from ._options import prepare_output_dir, refused_leaves_no_folder

    settings = PaperSettings(
        out_dir=args.out, fmu_dir=args.fmu_dir, config=args.config, step_size=args.step_size,
        stop_time=args.stop_time, rhos=tuple(args.rho), extra_rhos=tuple(args.extra_rho),
        ablation=not args.no_ablation, ablation_rho=args.ablation_rho, better_width=args.better_width,
        settle_time=args.settle_time, output_interval=args.output_interval, jobs=args.jobs)
    # everything that can be wrong with the command line is found before anything is built
    check_paper_settings(settings)  # UsageError -> exit 2 (cosim.cli)
    check_paper_config(settings.config)  # ConfigError -> exit 2
    prepare_output_dir(settings.fmu_dir, "--fmu-dir")
    try:
        # an FMU refusing a case's parameters (exit 2) removes the --out folders made here
        with refused_leaves_no_folder(settings.out_dir):
            prepare_output_dir(settings.out_dir, "--out")
            result = run_paper(settings, progress=None, command=_command(settings))
    except (RuntimeError, SimulationError) as exc:
        _log.debug("the paper's experiment failed", exc_info=True)
        print(f"rnfc-cosim paper: failed: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 1
    runs = [s.run for s in result.summaries]
    if result.interrupted:
        print(f"rnfc-cosim paper: interrupted; {len(runs)} finished run(s) written to "
              f"{settings.out_dir / 'traces'}, manifest.json says \"interrupted\"", file=sys.stderr)
        return 1
    failed = [run.case.name for run in runs if not run.completed]
    wrote = (f"wrote fig4_q1.png, fig5_q2.png, fig6_ise.png, summary.md, summary.csv, conditioning.csv, "
             f"manifest.json and {len(runs)} traces to {settings.out_dir}")
    if failed:
        print(f"rnfc-cosim paper: {len(failed)} of {len(runs)} runs failed ({', '.join(failed)}); {wrote}, "
              f"marked partial", file=sys.stderr)
        return 1
    print(f"rnfc-cosim paper: {wrote} ({len(runs)} runs, {result.wall_time:.0f} s)")
    return 0
