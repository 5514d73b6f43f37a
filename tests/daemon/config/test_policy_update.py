"""The [policy] keys of the update form: `update` and the `normalised_*` keys."""

from pathlib import Path
from typing import Any

import pytest

from daemon.config import Config, ConfigError, from_mapping, load
from daemon.core.learners import setup_from_config
from policy.acrl import UPDATE_FORM, UPDATE_FORMS, AcrlParams


def test_the_default_is_the_papers_algorithm_1() -> None:
    p = Config().policy
    assert p.update == "paper"
    params = setup_from_config(Config()).params
    assert params == AcrlParams.paper(51) and params.form == UPDATE_FORM
    assert (p.normalised_alpha_v, p.normalised_alpha_mu, p.normalised_td_rate,
            p.normalised_sigma_max) == (0.5, 0.08, 0.001, 2.0)


def test_normalised_takes_its_own_keys_and_the_shared_ones(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text("[policy]\nupdate = \"normalised\"\nnormalised_alpha_v = 0.4\n"
                 "normalised_alpha_mu = 0.05\nnormalised_td_rate = 0.01\n"
                 "normalised_sigma_max = 1.5\nalpha_sigma_ratio = 0.5\ngamma = 0.9\n"
                 "alpha_v = 0.3\n")
    params = setup_from_config(load(f)).params
    assert params.update == "normalised" and params.form == UPDATE_FORMS["normalised"]
    assert params.alpha_v == pytest.approx(0.4 / 51)  # not the paper's alpha_v
    assert params.alpha_mu == pytest.approx(0.05 / 51)
    assert params.alpha_sigma == pytest.approx(0.5 * 0.05 / 51)
    assert (params.td_rate, params.sigma_max, params.gamma) == (0.01, 1.5, 0.9)


def test_the_paper_ignores_the_normalised_keys() -> None:
    cfg = from_mapping({"policy": {"normalised_alpha_v": 0.9, "normalised_sigma_max": 0.5}})
    assert setup_from_config(cfg).params == AcrlParams.paper(51)


@pytest.mark.parametrize("key, value, fragment", [
    ("update", "fast", "must be one of 'paper', 'normalised', got 'fast'"),
    ("update", 1, "must be a string"),
    ("normalised_alpha_v", 1.5, "must be within [1e-09, 1] (the true-online critic"),
    ("normalised_alpha_v", 0.0, "must be within"),
    ("normalised_alpha_mu", 2.0, "must be within"),
    ("normalised_alpha_mu", "0.08", "must be a number"),
    ("normalised_td_rate", 0.0, "must be within [1e-06, 1]"),
    ("normalised_td_rate", 1.5, "must be within"),
    ("normalised_sigma_max", 0.001, "must be within [0.01, 6.6"),
    ("normalised_sigma_max", 100.0, "the MX-64's no-load speed"),
    ("normalised_sigma_max", float("nan"), "must be a finite number"),
])
def test_bad_values_are_named(key: str, value: Any, fragment: str) -> None:
    with pytest.raises(ConfigError) as info:
        from_mapping({"policy": {"update": "normalised", key: value}})
    msg = str(info.value)
    assert f"policy.{key}: " in msg and fragment in msg, msg


def test_a_sigma_bound_below_the_floor_is_named() -> None:
    with pytest.raises(ConfigError, match=r"policy\.normalised_sigma_max: must be at least "
                       r"policy\.sigma_min \(0\.5\), got 0\.2"):
        from_mapping({"policy": {"update": "normalised", "sigma_min": 0.5,
                                 "normalised_sigma_max": 0.2}})


def test_the_cli_refuses_a_bad_update_with_exit_2(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    from daemon.app.cli import main

    conf = tmp_path / "c.toml"
    conf.write_text("[policy]\nupdate = \"Normalised\"\n")
    assert main(["train", str(tmp_path / "none.csv"), "--out", str(tmp_path / "w.npz"),
                 "--config", str(conf)]) == 2
    err = capsys.readouterr().err
    assert "policy.update: must be one of 'paper', 'normalised'" in err
    assert "Traceback" not in err
