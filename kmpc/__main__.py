"""Command line: ``python -m kmpc reproduce|report|bench``."""
from __future__ import annotations

import argparse
import os
import sys
import time

from .profiles import PROFILES, ROOT, get_profile

NOTEBOOKS = sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb"))


def reproduce(args):
    """Execute every notebook in order with the chosen profile, once per seed. Seed 0 of ``paper``
    stores its outputs in the notebooks themselves; other runs store executed copies under ``build/``."""
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    if args.seeds < 1 or args.first_seed < 0:
        raise SystemExit(f"--seeds must be >= 1 and --first-seed >= 0, got {args.seeds} and {args.first_seed}")
    notebooks = NOTEBOOKS
    if args.only:
        notebooks = [p for p in NOTEBOOKS if p.name[:2] in args.only]
        if not notebooks:
            raise SystemExit(f"--only {' '.join(args.only)}: no notebook starts with these numbers "
                             f"(have {', '.join(p.name[:2] for p in NOTEBOOKS)})")
    for seed in seeds:
        run_seed(args.profile, seed, notebooks, partial=bool(args.only))
    if args.profile == "paper":
        from .report import write_report
        print(f"report: {write_report()} (and the README's headline table)")


def run_seed(profile_name, seed, notebooks, partial=False):
    import shutil

    import nbformat
    from nbclient import NotebookClient
    from tqdm import tqdm

    from .results import load, record

    prof = get_profile(profile_name, seed)
    os.environ["KMPC_PROFILE"], os.environ["KMPC_SEED"] = prof.name, str(prof.seed)
    os.environ.setdefault("MPLBACKEND", "Agg")
    in_place = prof.name == "paper" and prof.seed == 0
    out_nb = ROOT / "notebooks" if in_place else ROOT / "build" / prof.name / f"seed{prof.seed}" / "notebooks"
    out_nb.mkdir(parents=True, exist_ok=True)
    if not partial:
        # a full reproduction recomputes every stage; a partial one (--only) keeps the cache and results
        shutil.rmtree(prof.cache_dir, ignore_errors=True)
        (prof.out_dir / "results.json").unlink(missing_ok=True)
    t_all = time.time()
    times = {}
    for path in tqdm(notebooks, desc=f"reproduce ({prof.name}, seed {prof.seed})"):
        nb = nbformat.read(path, as_version=4)
        t0 = time.time()
        NotebookClient(nb, timeout=None, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}).execute()
        nbformat.write(nb, out_nb / path.name)
        times[path.name] = time.time() - t0
        tqdm.write(f"{path.name}: {times[path.name]:.0f} s")
    wall = time.time() - t_all
    if partial:  # partial runs add up: their notebooks' times are merged with the earlier ones
        times = load(prof).get("run_partial", {}).get("notebook_seconds", {}) | times
        wall = float(sum(times.values()))
    record("run" if not partial else "run_partial", dict(notebook_seconds=times, total_seconds=wall), prof)
    print(f"seed {prof.seed} done in {wall:.0f} s; figures and results.json in {prof.out_dir}")


def report(args):
    from .report import write_report
    path = write_report()
    print(f"written {path}")


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m kmpc", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("reproduce", help="run every notebook with a profile, write figures/ and results.json")
    r.add_argument("--profile", default="paper", choices=sorted(PROFILES))
    r.add_argument("--only", nargs="+", metavar="NN", help="run only these notebooks (e.g. 05 06), keeping the cache")
    r.add_argument("--seeds", type=int, default=1, help="number of independent seeds to run (default 1)")
    r.add_argument("--first-seed", type=int, default=0, help="first seed (default 0); seeds k >= 1 write to figures/seeds/")
    sub.add_parser("report", help="write figures/REPORT.md and README's headline table from the committed results of every seed")
    b = sub.add_parser("bench", help="NMPC solve times: paper-style formulation against ours")
    b.add_argument("--system", default="pendulum")
    b.add_argument("--steps", type=int, default=200)
    b.add_argument("--profile", default=None, choices=sorted(PROFILES))
    args = ap.parse_args(argv)
    if args.cmd == "reproduce":
        reproduce(args)
    elif args.cmd == "report":
        report(args)
    else:
        if args.profile:
            os.environ["KMPC_PROFILE"] = args.profile
        from .bench import main as bench_main
        bench_main(args)


if __name__ == "__main__":
    sys.exit(main())
