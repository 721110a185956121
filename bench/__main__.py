"""`make bench`: every area's benchmark, each printing a table of figures (not pass/fail).

`python -m bench [AREA ...]` (`make bench AREAS="potholes signs"`) runs some of them; each
area's own module takes options too: `python -m bench.potholes --help`.
"""

from __future__ import annotations

import importlib
import sys
import time

BENCHES = {
    "store": "bench.store",
    "synth": "bench.synth",
    "potholes": "bench.potholes",
    "signs": "bench.signs",
    "compare": "bench.compare",
    "survey": "bench.survey",
    "real": "bench.real",
    "fleet": "bench.fleet",
    "recording": "bench.recording",
    "long": "bench.long",
}


def main(argv: list[str] | None = None) -> int:
    areas = (argv if argv is not None else sys.argv[1:]) or list(BENCHES)
    unknown = [a for a in areas if a not in BENCHES]
    if unknown:
        print(f"error: unknown bench area(s) {', '.join(unknown)}; have {', '.join(BENCHES)}", file=sys.stderr)
        return 2
    for area in areas:
        print(f"\n=== bench: {area} ===", flush=True)
        t0 = time.perf_counter()
        importlib.import_module(BENCHES[area]).main([])
        print(f"({area}: {time.perf_counter() - t0:.1f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
