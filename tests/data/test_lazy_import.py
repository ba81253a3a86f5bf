"""``import needlefuse.data`` does not import the simulator (issue 22: every command paid ~1.8 s)."""

from __future__ import annotations

import json
import subprocess
import sys

import needlefuse.data as data

_PROBE = """
import json, sys
import needlefuse.data as d
heavy = sorted(m for m in sys.modules
               if m.startswith(("scipy.signal", "scipy.stats")) or m.startswith("needlefuse.data._sim_"))
before = heavy
d.simulate_log  # first use imports the simulator
after = sorted(m for m in sys.modules if m.startswith("needlefuse.data._sim_"))
print(json.dumps({"before": before, "after": after, "all_in_dir": sorted(set(d.__all__) - set(dir(d)))}))
"""


def test_import_data_leaves_the_simulator_out() -> None:
    out = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, check=True)
    got = json.loads(out.stdout)
    assert got["before"] == []
    # the names still work: the first use imports what defines them
    assert "needlefuse.data._sim_insertion" in got["after"]
    assert got["all_in_dir"] == []


def test_lazy_names_are_the_simulator_objects() -> None:
    from needlefuse.data import _sim_beam, _sim_insertion, _sim_tissue

    assert data.simulate_log is _sim_insertion.simulate_log
    assert data.paper_needle is _sim_beam.paper_needle
    assert data.TISSUES is _sim_tissue.TISSUES
    for name in data.__all__:
        assert getattr(data, name) is not None


def test_unknown_name_is_an_attribute_error() -> None:
    try:
        data.no_such_name  # noqa: B018
    except AttributeError as err:
        assert "no_such_name" in str(err)
    else:  # pragma: no cover
        raise AssertionError("expected AttributeError")
