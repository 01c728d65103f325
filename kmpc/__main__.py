"""Command line: ``python -m kmpc reproduce|bench``."""
from __future__ import annotations

import argparse
import os
import sys
import time

from .profiles import PROFILES, ROOT, get_profile

NOTEBOOKS = sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb"))


def reproduce(args):
    """Execute every notebook in order with the chosen profile; store outputs in place for ``paper``."""
    import nbformat
    from nbclient import NotebookClient
    from tqdm import tqdm

    prof = get_profile(args.profile)
    os.environ["KMPC_PROFILE"] = prof.name
    os.environ.setdefault("MPLBACKEND", "Agg")
    out_nb = ROOT / "notebooks" if prof.name == "paper" else prof.out_dir / "notebooks"
    out_nb.mkdir(parents=True, exist_ok=True)
    notebooks = NOTEBOOKS
    if args.only:
        # a partial re-run keeps the cached stages and the other notebooks' results
        notebooks = [p for p in NOTEBOOKS if p.name[:2] in args.only]
        if not notebooks:
            raise SystemExit(f"--only {' '.join(args.only)}: no notebook starts with these numbers "
                             f"(have {', '.join(p.name[:2] for p in NOTEBOOKS)})")
    else:
        import shutil
        shutil.rmtree(prof.cache_dir, ignore_errors=True)   # a reproduction recomputes every stage
        (prof.out_dir / "results.json").unlink(missing_ok=True)
    t_all = time.time()
    for path in tqdm(notebooks, desc=f"reproduce ({prof.name})"):
        nb = nbformat.read(path, as_version=4)
        t0 = time.time()
        NotebookClient(nb, timeout=None, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}).execute()
        nbformat.write(nb, out_nb / path.name)
        tqdm.write(f"{path.name}: {time.time() - t0:.0f} s")
    print(f"done in {time.time() - t_all:.0f} s; figures and results.json in {prof.out_dir}")


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m kmpc", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("reproduce", help="run every notebook with a profile, write figures/ and results.json")
    r.add_argument("--profile", default="paper", choices=sorted(PROFILES))
    r.add_argument("--only", nargs="+", metavar="NN", help="run only these notebooks (e.g. 05 06), keeping the cache")
    b = sub.add_parser("bench", help="NMPC solve times: paper-style formulation against ours")
    b.add_argument("--system", default="pendulum")
    b.add_argument("--steps", type=int, default=200)
    b.add_argument("--profile", default=None, choices=sorted(PROFILES))
    args = ap.parse_args(argv)
    if args.cmd == "reproduce":
        reproduce(args)
    else:
        if args.profile:
            os.environ["KMPC_PROFILE"] = args.profile
        from .bench import main as bench_main
        bench_main(args)


if __name__ == "__main__":
    sys.exit(main())
