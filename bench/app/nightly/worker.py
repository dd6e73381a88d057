"""One nightly case in a process of its own: ``python -m bench.app.nightly.worker SPEC OUT``.

The local pool starts one of these per case, so that a case that hangs can be killed
(its process group) at its timeout without taking a pool down, and every case starts from
a fresh interpreter, as it would on a cluster's worker.  SPEC is the ``CaseSpec`` as JSON,
OUT the file the result dict is written to (stdout stays free for stray prints).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from bench.app.nightly.case import CaseSpec, run_case
from bench.app.nightly.output import write_atomic


def main(argv: list[str]) -> int:
    spec = CaseSpec(**json.loads(argv[0]))
    write_atomic(Path(argv[1]), json.dumps(run_case(spec)) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
