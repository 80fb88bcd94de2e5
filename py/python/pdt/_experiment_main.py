"""``python -m pdt.experiment FILE [--ray ADDRESS]``: :func:`pdt.experiment.run` as a command."""

from __future__ import annotations

import argparse
import json
import sys
from typing import List, Optional

from . import _pdt
from .experiment import run


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m pdt.experiment",
        description="Run an experiment file (pdt experiment's format: datasets x methods x label "
                    "sizes x seeds) on this machine or as Ray tasks, then write its report.",
        epilog="Examples:\n  python -m pdt.experiment experiments/smoke.toml --jobs 2\n"
               "  python -m pdt.experiment experiments/table1.toml --ray auto\n\n"
               "Each job writes runs/NAME/JOB-ID/; running the same file again skips finished jobs.",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", help="an experiment file (experiments/*.toml)")
    p.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                   help="run as Ray tasks: on the cluster at ADDRESS (auto, ray://HOST:10001), or "
                        "without one on a Ray started here")
    p.add_argument("--runs", default="runs", help="where experiments keep their jobs (default runs/)")
    p.add_argument("--jobs", type=int, default=1, help="local executor: jobs at once (default 1)")
    p.add_argument("--threads", type=int, default=None,
                   help="compute threads per job (default: the file's, an earlier run's, else one "
                        "per Ray task or the cores shared out locally)")
    p.add_argument("--json", action="store_true", help="print one JSON summary on stdout")
    a = p.parse_args(argv)
    if a.threads is not None and a.threads < 1:
        p.error("--threads: at least 1")
    executor, address = ("local", None) if a.ray is None else ("ray", a.ray or None)
    try:
        result = run(a.file, executor, runs=a.runs, jobs=a.jobs, threads=a.threads, address=address)
    except (_pdt.PdtError, ValueError, FileNotFoundError, ImportError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as e:
        print(f"stopped: {e}", file=sys.stderr)
        return 130
    print(json.dumps(result.to_dict(), indent=2) if a.json else result.message)
    return 0
