"""`needlefuse tune`, `--config` and `evaluate --cv`: the objective, the file, the runners, bad input."""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib

import numpy as np
import pytest
from typer.testing import CliRunner

from needlefuse.cli import app
from needlefuse.cli.evaluation import evaluate_logs
from needlefuse.cli.evaluation._tune import TUNABLE, cross_validate, trial_terms, tune_logs
from needlefuse.data import InsertionProtocol, SensorModel, write_log
from needlefuse.fusion import VARIANT_CONFIGS, FilterConfig, detection_predictions, run_filter

PROTO = InsertionProtocol(final_depth_m=0.04, rest_before_s=0.2, rest_after_s=0.2)


@pytest.fixture(scope="module")
def log(simulated_log):
    return simulated_log("gelatin-160", 3, 21, protocol=PROTO)


@pytest.fixture(scope="module")
def log_path(log, tmp_path_factory):
    p = tmp_path_factory.mktemp("tune") / "gel.h5"
    write_log(log, p)
    return p


# -- the predictions the objective is made of ------------------------------------------------
def test_kf_us_predictions_are_the_filters_own_innovations(log):
    # computed again from the stored pre-detection states: the kernel's in-loop NIS
    trial = next(iter(log.trials.values()))
    cfg = VARIANT_CONFIGS["kf-us"]
    pred = detection_predictions(log.needle, trial.ft, trial.us, config=cfg)
    kernel = run_filter(log.needle, trial.ft, trial.us, config=cfg).estimate.us_nis
    ok = np.isfinite(kernel)
    assert ok.sum() > 50
    np.testing.assert_allclose(pred.nis()[ok], kernel[ok], rtol=1e-9)


def test_kf_prediction_variance_at_the_tip_is_its_reported_sigma(log):
    # a detection exactly at a sample time and at the tip: the error-model variance
    # of the shape there must be the reported tip variance (a different code path)
    trial = next(iter(log.trials.values()))
    cfg = VARIANT_CONFIGS["kf"]
    est = run_filter(log.needle, trial.ft, None, config=cfg).estimate
    ks = np.array([900, 1500, 2300])
    us = dataclasses.replace(
        trial.us, time_s=trial.ft.time_s[ks], z_m=np.full(3, log.needle.length_m),
        deflection_m=np.zeros(3), sigma_m=np.full(3, 1e-4), available_time_s=None,
    )
    pred = detection_predictions(log.needle, trial.ft, us, config=cfg)
    r = 1e-4**2 + cfg.us_model_sigma_m**2
    np.testing.assert_allclose(pred.variance_m2 - r, est.tip_sigma_m[ks] ** 2, rtol=1e-9)
    np.testing.assert_allclose(-pred.residual_m, est.tip_m[ks], rtol=1e-12)


def test_objective_terms_by_hand(log):
    # the Gaussian + uniform-outlier negative log-likelihood, recomputed from the predictions
    item = (log.needle, next(iter(log.trials.values())))
    cfg = VARIANT_CONFIGS["kf-us"]
    total, count = trial_terms(item, ("kf-us", cfg, "innovations"))
    pred = detection_predictions(item[0], item[1].ft, item[1].us, config=cfg)
    ok = np.isfinite(pred.residual_m)
    nis = pred.residual_m[ok] ** 2 / pred.variance_m2[ok]
    eps, width = 0.05, 0.01
    expect = sum(
        -math.log((1 - eps) * math.exp(-0.5 * q) / math.sqrt(2 * math.pi * s) + eps / width)
        for s, q in zip(pred.variance_m2[ok], nis)
    )
    assert count == ok.sum()
    assert total == pytest.approx(expect, rel=1e-12)


# -- tuning --------------------------------------------------------------------------------
def test_max_evaluations_is_a_hard_budget_and_the_best_point_is_returned(log):
    # kf-us tunes 6+ fields: one finite-difference gradient alone needs more than 3
    res = tune_logs([log], "kf-us", jobs=1, max_evaluations=3)
    assert res.evaluations == 3 == len(res.history)
    assert res.initial_value == res.history[0]          # the start is evaluated once
    assert res.value == min(res.history)
    assert not res.converged and "budget" in res.message
    one = tune_logs([log], "kf-us", jobs=1, max_evaluations=1)
    assert one.evaluations == 1 and one.value == one.initial_value
    assert one.config == VARIANT_CONFIGS["kf-us"]       # nothing better was seen: the start


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["kf-us", "kf"])
def test_tune_lowers_the_objective_within_bounds(log, variant):
    res = tune_logs([log], variant, jobs=1, max_evaluations=12)
    assert res.value <= res.initial_value
    assert res.evaluations >= 2
    for p in res.params:
        v = getattr(res.config, p.name)
        assert p.lower * (1 - 1e-12) <= v <= p.upper * (1 + 1e-12)
    # nothing but the tuned fields changes
    untouched = {f.name for f in dataclasses.fields(FilterConfig)} - {p.name for p in res.params}
    for name in untouched:
        assert getattr(res.config, name) == getattr(VARIANT_CONFIGS[variant], name)
    if variant == "kf":
        # kf: only what its sigma's world model assumes is tuned: the estimate is the default's
        trial = next(iter(log.trials.values()))
        a = run_filter(log.needle, trial.ft, None, config=VARIANT_CONFIGS["kf"]).estimate
        b = run_filter(log.needle, trial.ft, None, config=res.config).estimate
        np.testing.assert_array_equal(a.tip_m, b.tip_m)
        assert not np.array_equal(a.tip_sigma_m, b.tip_sigma_m, equal_nan=True)


@pytest.mark.slow
def test_tune_is_the_same_serially_on_a_pool_and_on_dask(log):
    serial = tune_logs([log], "kf-us", jobs=1, max_evaluations=6)
    pool = tune_logs([log], "kf-us", jobs=2, max_evaluations=6)
    assert pool.config == serial.config and pool.history == serial.history
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        dask = tune_logs([log], "kf-us", scheduler=cluster.scheduler_address, max_evaluations=6)
    assert dask.config == serial.config and dask.history == serial.history


def test_tune_needs_detections(log):
    from needlefuse.model import DataError

    trials = {k: dataclasses.replace(t, us=None) for k, t in log.trials.items()}
    bare = dataclasses.replace(log, trials=trials)
    with pytest.raises(DataError, match="no ultrasound detections"):
        tune_logs([bare], "kf-us", jobs=1, max_evaluations=2)


def test_tunable_fields_exist():
    names = {f.name for f in dataclasses.fields(FilterConfig)}
    for params in TUNABLE.values():
        assert {p.name for p in params} <= names


# -- the command line -----------------------------------------------------------------------
@pytest.mark.slow
def test_tune_command_writes_a_config_that_evaluate_uses(log_path, tmp_path):
    out = tmp_path / "tuned.toml"
    r = CliRunner().invoke(app, ["tune", str(log_path), "--variant", "kf-us", "--out", str(out),
                                 "--max-evaluations", "4", "-j", "1"])
    assert r.exit_code == 0, r.output
    doc = tomllib.loads(out.read_text())
    assert doc["variant"] == "kf-us" and doc["tuning"]["objective"] == "innovations"
    assert doc["tuning"]["logs"][0]["sha256"]
    cfg = FilterConfig.from_toml(out, variant="kf-us")
    j = CliRunner().invoke(app, ["evaluate", str(log_path), "-m", "kf-us", "--config", str(out), "--json",
                                 "--no-timing"])
    assert j.exit_code == 0, j.output
    row = json.loads(j.stdout)["results"][0]
    lib = evaluate_logs([str(log_path)], ["kf-us"], depths_mm=(), configs={"kf-us": cfg}).results[0]
    assert row["mae_mm"] == lib["mae_mm"] and row["nis_mean"] == lib["nis_mean"]
    # refuses to overwrite; a config for another variant is a usage error
    again = CliRunner().invoke(app, ["tune", str(log_path), "--variant", "kf-us", "--out", str(out)])
    assert again.exit_code == 2 and "exists" in again.output
    wrong = CliRunner().invoke(app, ["evaluate", str(log_path), "-m", "kf", "--config", str(out)])
    assert wrong.exit_code == 2 and "'kf-us'" in wrong.output
    est = CliRunner().invoke(app, ["estimate", str(log_path), "-m", "kf-us", "--config", str(out),
                                   "--out", str(tmp_path / "res.h5")])
    assert est.exit_code == 0, est.output


@pytest.mark.parametrize(
    "body, needle",
    [
        ("[config]\nrw_tipp = 1.0\n", "config.rw_tipp: unknown key"),
        ("[config]\nus_sigma_m = -1e-4\n", "us_sigma_m must be finite and > 0"),
    ],
)
def test_bad_config_files_are_usage_errors(log_path, tmp_path, body, needle):
    cfg = tmp_path / "bad.toml"
    cfg.write_text('format = "needlefuse-filter-config"\nversion = 1\nvariant = "kf-us"\n' + body)
    r = CliRunner().invoke(app, ["evaluate", str(log_path), "-m", "kf-us", "--config", str(cfg)])
    assert r.exit_code == 2
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "bad.toml" in lines[0] and needle in lines[0]


@pytest.mark.slow
def test_tune_usage_errors_write_nothing(log_path, tmp_path):
    out = tmp_path / "t.toml"
    for args, code, needle in [
        (["--variant", "model3"], 2, "--variant"),
        (["--variant", "kf", "--objective", "rmse"], 2, "--objective"),
        (["--variant", "kf-us", "--scheduler", "tcp://127.0.0.1:9"], 2, "cannot reach the Dask scheduler"),
    ]:
        r = CliRunner().invoke(app, ["tune", str(log_path), "--out", str(out), *args])
        assert r.exit_code == code, (args, r.output)
        assert needle in r.output and len([ln for ln in r.output.splitlines() if ln.strip()]) == 1
        assert not out.exists()


def test_tune_without_detections_is_bad_data(tmp_path, simulated_log):
    bare = simulated_log("gelatin-160", 2, 3, protocol=PROTO, sensors=SensorModel(include_us=False))
    p = tmp_path / "bare.h5"
    write_log(bare, p)
    r = CliRunner().invoke(app, ["tune", str(p), "--variant", "kf-us", "--out", str(tmp_path / "t.toml")])
    assert r.exit_code == 3 and "no ultrasound detections" in r.output
    assert not (tmp_path / "t.toml").exists()


# -- cross-validation -------------------------------------------------------------------------
@pytest.mark.slow
def test_cross_validation_tunes_without_the_held_out_trial(log, log_path):
    cv = cross_validate([log], ["kf-us"], names=[str(log.path)], jobs=1, max_evaluations=4)
    assert len(cv.folds) == len(log.trials) and not cv.skipped
    for fold in cv.folds:
        assert f"{fold['file']}:{fold['trial']}" not in fold["tuned_on"]
        assert len(fold["tuned_on"]) == len(log.trials) - 1
    # each held-out trial's configuration is what tuning on the others gives
    first = cv.folds[0]
    others = dataclasses.replace(log, trials={k: t for k, t in log.trials.items() if k != first["trial"]})
    alone = tune_logs([others], "kf-us", jobs=1, max_evaluations=4)
    assert cv.trial_configs[(first["file"], first["trial"])]["kf-us"] == alone.config
    r = CliRunner().invoke(app, ["evaluate", str(log_path), "-m", "kf-us,model3", "--cv", "--cv-evaluations",
                                 "3", "--json", "--no-timing"])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["provenance"]["cross_validation"]["scheme"] == "leave-one-trial-out per tissue"
    assert {row["model"] for row in doc["results"]} == {"kf-us", "model3"}
