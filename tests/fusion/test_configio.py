"""FilterConfig <-> TOML: exact round trip, strict reading (each bad file names its key)."""

from __future__ import annotations

import dataclasses
import tomllib

import pytest

from needlefuse.fusion import VARIANT_CONFIGS, FilterConfig
from needlefuse.fusion._configio import config_from_toml, config_to_toml, read_config
from needlefuse.model import ParameterError


@pytest.mark.parametrize("variant", sorted(VARIANT_CONFIGS))
def test_round_trip_is_exact(variant):
    # awkward doubles: not representable in short decimal, tiny, huge, infinite
    cfg = dataclasses.replace(
        VARIANT_CONFIGS[variant], rw_q_n_per_m_per_sqrt_m=0.1 + 0.2, us_sigma_m=1.234567890123e-7,
        ft_max_fy_n=float("inf"), rw_time_fraction=2.5e-300,
    )
    text = config_to_toml(cfg, variant, tuning={"objective": "innovations", "logs": [{"file": "a b\"c.h5"}]})
    back, v, tuning = config_from_toml(text)
    assert v == variant
    for f in dataclasses.fields(FilterConfig):
        a, b = getattr(cfg, f.name), getattr(back, f.name)
        assert type(a) is type(b) and a == b, f.name
    assert tuning["logs"][0]["file"] == 'a b"c.h5'


def test_every_field_is_written():
    doc = tomllib.loads(config_to_toml(FilterConfig(), "kf-us", version="9.9"))
    assert set(doc["config"]) == {f.name for f in dataclasses.fields(FilterConfig)}
    assert doc["format"] == "needlefuse-filter-config" and doc["version"] == 1
    assert doc["needlefuse_version"] == "9.9"


HEAD = 'format = "needlefuse-filter-config"\nversion = 1\nvariant = "kf-us"\n'


def test_missing_fields_keep_the_variants_defaults():
    text = HEAD.replace('"kf-us"', '"kf"') + "[config]\nrw_tip_n_per_sqrt_m = 0.5\n"
    cfg, _, _ = config_from_toml(text)
    assert cfg == dataclasses.replace(VARIANT_CONFIGS["kf"], rw_tip_n_per_sqrt_m=0.5)




@pytest.mark.parametrize(
    "text, needle",
    [
        ("this is = = not toml", "not a valid TOML"),
        ('format = "other"\nversion = 1\nvariant = "kf"\n', "format"),
        ('format = "needlefuse-filter-config"\nversion = 2\nvariant = "kf"\n', "version"),
        ('format = "needlefuse-filter-config"\nversion = 1\nvariant = "model3"\n', "variant"),
        (HEAD + "colour = 1\n", "colour: unknown key"),
        (HEAD + "[config]\nrw_tipp = 1.0\n", "config.rw_tipp: unknown key"),
        (HEAD + "[config]\nrw_tip_n_per_sqrt_m = -1.0\n", "rw_tip_n_per_sqrt_m must be"),
        (HEAD + "[config]\nus_sigma_m = \"0.2 mm\"\n", "config.us_sigma_m: expected a number"),
        (HEAD + "[config]\ntip_load = 1\n", "config.tip_load: expected true or false"),
        (HEAD + "[config]\norder = 1.5\n", "config.order: expected an integer"),
        (HEAD + "[config]\nft_noise_inflation = 0.5\n", "ft_noise_inflation must be >= 1"),
    ],
)
def test_bad_files_name_the_problem(text, needle):
    with pytest.raises(ParameterError) as err:
        config_from_toml(text, source="tuned.toml")
    msg = str(err.value)
    assert msg.startswith("tuned.toml: ") and needle in msg and "\n" not in msg


def test_wrong_variant_for_the_command():
    text = config_to_toml(VARIANT_CONFIGS["kf"], "kf")
    with pytest.raises(ParameterError, match="for 'kf', not 'kf-us'"):
        config_from_toml(text, source="t.toml", variant="kf-us")


def test_unreadable_file(tmp_path):
    with pytest.raises(ParameterError, match="cannot read the config file"):
        read_config(tmp_path / "missing.toml")
    bad = tmp_path / "bin.toml"
    bad.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(ParameterError, match="bin.toml"):
        read_config(bad)
