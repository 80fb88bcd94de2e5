"""``python -m pdt ARGS`` (and the ``pdt`` script pip installs): the ``pdt`` command line.

It is the binary's own code (``pdt_cli::run``), so every command, flag, message and exit status is
the same; ``pdt experiment`` starts its jobs as ``python -m pdt`` again.
"""

from __future__ import annotations

import signal
import sys
from typing import Optional, Sequence

from . import _pdt


def main(argv: Optional[Sequence[str]] = None) -> int:
    # Ctrl-C and SIGTERM end the command as they end the binary: the command line installs its
    # own handlers (a run saves, says so in one line, exits 130). Until it has, Python's handler
    # would only set a flag nobody reads while Rust runs.
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    return _pdt.cli(list(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    sys.exit(main())
