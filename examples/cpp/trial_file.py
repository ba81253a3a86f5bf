"""Write a recorded trial as the C++ client's input file (``needlefuse_client TRIAL.txt``).

One line per event in live order: ``ft TIME DEPTH FX FY FZ MX MY MZ`` at the sample's time,
``us TIME Z DEFLECTION SIGMA`` once the detection is available (SI units; ``repr`` floats, so
the client reads exactly the values the log holds).  Used by the example's test and benchmark.

    python examples/cpp/trial_file.py LOG.h5 TRIAL_NAME OUT.txt
"""

from __future__ import annotations

import sys
from pathlib import Path


def trial_lines(trial) -> list[str]:
    """The trial's events as the client's input lines, in the order a live loop sees them."""
    ft, us = trial.ft, trial.us
    ev = [(float(t), 0, k) for k, t in enumerate(ft.time_s)]
    ev += [(float(a), 1, j) for j, a in enumerate(us.available_s)]
    ev.sort()
    lines = []
    for _, kind, i in ev:
        if kind == 0:
            vals = [ft.time_s[i], ft.depth_m[i], *ft.wrench[i]]
            lines.append("ft " + " ".join(repr(float(v)) for v in vals))
        else:
            vals = [us.time_s[i], us.z_m[i], us.deflection_m[i], us.sigma_m[i]]
            lines.append("us " + " ".join(repr(float(v)) for v in vals))
    return lines


def write_trial_file(trial, path: Path) -> None:
    Path(path).write_text("\n".join(trial_lines(trial)) + "\n")


if __name__ == "__main__":
    from needlefuse.data import read_log

    if len(sys.argv) != 4:
        raise SystemExit(__doc__.splitlines()[-1].strip())
    log = read_log(sys.argv[1])
    write_trial_file(log.trials[sys.argv[2]], Path(sys.argv[3]))
