"""Execute the notebooks in place, so that they are committed with their outputs.

    python notebooks/execute.py                      # every notebook at its full sizes
    python notebooks/execute.py --small 02 03        # these at the test suite's small sizes

A notebook run small says so in its first output cell (``SMALL = True``).
Needs the ``test`` extra (nbclient, nbformat, ipykernel).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import nbclient
import nbformat

HERE = Path(__file__).resolve().parent


def strip_stderr(nb) -> None:
    """Drop the cells' stderr streams (progress bars, warnings): they are the run's, not the results."""
    for cell in nb.cells:
        if cell.cell_type == "code":
            cell.outputs = [o for o in cell.outputs if not (o.output_type == "stream" and o.name == "stderr")]


def execute(path: Path, small: bool, timeout: int) -> float:
    """Run one notebook top to bottom in a fresh kernel and write it back with its outputs; seconds taken."""
    os.environ["EHS_JAX_NOTEBOOK_SMALL"] = "1" if small else "0"  # the kernel inherits the environment
    nb = nbformat.read(path, as_version=4)
    start = time.perf_counter()
    nbclient.NotebookClient(nb, timeout=timeout, kernel_name="python3",
                            resources={"metadata": {"path": str(path.parent)}}).execute()
    strip_stderr(nb)
    tmp = path.with_suffix(".ipynb.tmp")
    nbformat.write(nb, tmp)
    tmp.replace(path)  # atomically: an interrupted run leaves the committed notebook as it was
    return time.perf_counter() - start


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--small", nargs="*", default=[], metavar="PREFIX",
                    help="notebooks (by name prefix, e.g. 02) to run at the test suite's small sizes")
    ap.add_argument("--only", nargs="*", default=None, metavar="PREFIX", help="run only these notebooks")
    ap.add_argument("--timeout", type=int, default=3600, help="per cell [s]")
    args = ap.parse_args(argv)
    for path in sorted(HERE.glob("*.ipynb")):
        if args.only is not None and not any(path.name.startswith(p) for p in args.only):
            continue
        small = any(path.name.startswith(p) for p in args.small)
        print(f"{path.name} ({'small' if small else 'full'} sizes) ...", flush=True)
        print(f"  {execute(path, small, args.timeout):.0f} s")


if __name__ == "__main__":
    main()
