"""`needlefuse simulate --tissue` takes the contrast family; the default stays the benchmark's."""

from __future__ import annotations

import numpy as np
from typer.testing import CliRunner

from needlefuse.cli import app
from needlefuse.data import InsertionProtocol, read_log, simulate_log


def test_simulate_takes_a_contrast_preset_and_names_it_when_unknown(tmp_path):
    runner = CliRunner()
    out = tmp_path / "sim"
    res = runner.invoke(app, ["simulate", str(out), "--trials", "1", "--tissue", "layered-phantom",
                              "--final-depth-mm", "30", "--seed", "3"])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in out.iterdir()) == ["layered-phantom.h5"]
    log = read_log(out / "layered-phantom.h5")
    same = simulate_log("layered-phantom", n_trials=1, seed=3,
                        protocol=InsertionProtocol(final_depth_m=0.03))
    np.testing.assert_array_equal(log.trials["t1"].ft.wrench, same.trials["t1"].ft.wrench)
    res = runner.invoke(app, ["simulate", str(tmp_path / "x"), "--tissue", "jelly"])
    assert res.exit_code == 2 and "stiff-phantom" in res.stderr and "gelatin-160" in res.stderr
