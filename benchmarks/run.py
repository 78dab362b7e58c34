"""Run `adrctl bench` and write benchmarks/results.json and benchmarks/results.md.

    python benchmarks/run.py            # the full run (states its time)
    python benchmarks/run.py --quick    # within 2 minutes

Any other option of `adrctl bench` is passed through (`--only`, `--threads`, ...). The code
lives in `adrctl.bench`, so an installed adrctl runs the same benchmarks as `adrctl bench`.
"""

from __future__ import annotations

import sys
from pathlib import Path

from adrctl.cli import main

HERE = Path(__file__).resolve().parent

if __name__ == "__main__":
    args = sys.argv[1:]
    sys.exit(
        main(
            [
                "bench",
                *args,
                "--output",
                str(HERE / "results.json"),
                "--markdown",
                str(HERE / "results.md"),
            ]
        )
    )
