"""`skycell experiment`'s command line: the flags, and the lines it prints when done; the work
is tools/experiment/runner.py's `run_experiment`."""

from __future__ import annotations

from pathlib import Path

from skycell.tools.experiment import files, spec
from skycell.tools.experiment.runner import run_experiment


def register(sub) -> None:
    p = sub.add_parser(
        "experiment",
        help="the paper's comparisons (experiments/*.toml): train, evaluate, plot, report",
    )
    p.add_argument("name", metavar="NAME", help="one of: " + ", ".join(spec.available()))
    p.add_argument("--schedule", default="smoke", help="smoke, cpu or paper (default: smoke)")
    p.add_argument(
        "--workers", type=int, default=None, help="cells run in parallel processes (default 1)"
    )
    p.add_argument(
        "--ray",
        default=None,
        metavar="ADDRESS",
        help="run every cell as a task on a Ray cluster: HOST:PORT of its head, auto (the "
        "cluster this machine belongs to) or local (start one here); docs/CLUSTER.md",
    )
    p.add_argument(
        "--device",
        default="cpu",
        help="where the learners train: cpu (default), cuda or cuda:N (a GPU per learner cell)",
    )
    p.add_argument("--out", default=None, help="default: results/NAME-SCHEDULE")
    p.add_argument("--methods", default=None, help="a comma-separated subset of the file's")
    p.add_argument("--csv", default=None, metavar="PATH", help="user positions (dublin)")
    p.add_argument("--quiet", action="store_true")
    p.add_argument(
        "--report-only",
        action="store_true",
        help="compute nothing: rebuild tables, figures and report from the finished cells",
    )
    p.add_argument(
        "--export",
        default=None,
        metavar="DIR",
        help="then copy what a campaign commits (finished cells without checkpoints, the "
        "tables) to DIR, e.g. results/NAME-SCHEDULE (results/README.md)",
    )
    p.add_argument(
        "--reuse-from",
        default=None,
        metavar="DIR",
        help="first copy the cells another campaign folder already computed (same commit, "
        "budget and loaded scenarios; tools/experiment/reuse.py), e.g. mobility's gmm points "
        "from uav-count's 8-UAV ones",
    )
    p.set_defaults(func=_cmd)


def _cmd(args) -> int:
    methods = [m.strip() for m in args.methods.split(",")] if args.methods else None
    res = run_experiment(
        args.name,
        args.schedule,
        out=args.out,
        workers=args.workers,
        methods=methods,
        csv=args.csv,
        progress=not args.quiet,
        report_only=args.report_only,
        ray=args.ray,
        device=args.device,
        reuse_from=args.reuse_from,
    )
    missing = f", {res['missing']} not yet computed" if res.get("missing") else ""
    if args.export:
        print(files.export(Path(res["out"]), Path(args.export)))
    print(
        f"experiment: {res['cells']} cells ({res['computed']} computed now{missing}); "
        f"{res['cells_csv']}, {res['summary_csv']}, {res['report']} and the figures in {res['out']}"
    )
    return 0
