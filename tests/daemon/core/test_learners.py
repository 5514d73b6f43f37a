"""Weights files checked against the configuration: the learning tick, the action hold and
the update form (`policy.update`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from daemon_kit import make_cfg, make_daemon, run_with

from daemon.app.synthetic import generate_demonstration
from daemon.config import Config, from_mapping
from daemon.core import learners
from daemon.core.controller import Mode
from daemon.core.runtime import Daemon
from daemon.core.startup import RunOptions, StartupError
from daemon.devices.registry import Devices
from daemon.devices.simulated import person_for
from drivers.sim.fakes import fakes_from_config
from policy.acrl import UPDATE_FORM, UPDATE_FORMS
from policy.acrl_layout import TD_W
from policy.training import Replay, train
from policy.weights import WeightsError, save_weights


def _cfg(tmp_path: Path, tick_s: float = 0.04, hold_s: float = 0.075,
         update: str = "paper") -> Config:
    return from_mapping({"daemon": {"state_dir": str(tmp_path / "state"),
                                    "event_loop": "asyncio", "tick_s": tick_s,
                                    "action_hold_s": hold_s},
                         "policy": {"update": update}})


def _saved(tmp_path: Path, cfg: Config, name: str = "w.npz") -> Path:
    setup = learners.setup_from_config(cfg)
    bank = setup.new_bank()
    bank.load_arrays({k: np.full_like(v, 0.01) for k, v in bank.arrays(setup.params).items()})
    path = tmp_path / name
    learners.save(path, setup, bank, {"test": True})
    return path


def test_the_file_records_the_training_tick_and_hold(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path, 0.05, 0.1)
    bank, meta = learners.load(_saved(tmp_path, cfg), learners.setup_from_config(cfg))
    assert (meta["tick_s"], meta["action_hold_s"]) == (0.05, 0.1)
    assert bank.n_learners == 3


@pytest.mark.parametrize("tick_s, hold_s, fragments", [
    (0.05, 0.075, ["trained with daemon.tick_s = 0.04 s, this configuration has 0.05 s"]),
    (0.04, 0.08, ["trained with daemon.action_hold_s = 0.075 s, this configuration has "
                  "0.08 s"]),
    (0.02, 0.05, ["daemon.tick_s = 0.04 s", "0.02 s", "daemon.action_hold_s = 0.075 s",
                  "0.05 s"]),
])
def test_another_tick_or_hold_is_refused_naming_both_values(
        tmp_path: Path, tick_s: float, hold_s: float, fragments: list[str]) -> None:
    path = _saved(tmp_path, _cfg(tmp_path))
    with pytest.raises(WeightsError) as info:
        learners.load(path, learners.setup_from_config(_cfg(tmp_path, tick_s, hold_s)))
    msg = str(info.value)
    assert msg.startswith(f"{path}: ") and msg.endswith(": retrain"), msg
    for f in fragments:
        assert f in msg, msg


def _legacy(tmp_path: Path, cfg: Config, drop: tuple[str, ...], **extra: Any) -> Path:
    """A file with the learner layout but without (or with odd) timing fields."""
    setup = learners.setup_from_config(cfg)
    meta = {**setup.describe(), "hyper_parameters": setup.params.describe(),
            "update_form": UPDATE_FORM, "tick_s": setup.tick_s,
            "action_hold_s": setup.hold_s, "training": {}, **extra}
    for key in drop:
        del meta[key]
    path = tmp_path / "legacy.npz"
    save_weights(path, setup.new_bank().arrays(setup.params), meta)
    return path


def test_a_file_without_the_timing_fields_is_refused(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path)
    path = _legacy(tmp_path, cfg, ("tick_s", "action_hold_s"))
    with pytest.raises(WeightsError) as info:
        learners.load(path, learners.setup_from_config(cfg))
    msg = str(info.value)
    assert msg.startswith(f"{path}: records no tick_s (the daemon.tick_s it was trained with)")
    assert "records no action_hold_s" in msg and "0.075 s" in msg and "retrain" in msg


@pytest.mark.parametrize("value", ["0.04", True, None, [0.04]])
def test_a_timing_field_that_is_not_a_number_is_refused(tmp_path: Path, value: Any) -> None:
    cfg = _cfg(tmp_path)
    path = _legacy(tmp_path, cfg, (), tick_s=value)
    with pytest.raises(WeightsError, match=r"legacy\.npz: .*tick_s"):
        learners.load(path, learners.setup_from_config(cfg))


def test_same_seed_gives_bit_identical_weights(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path)
    setup = learners.setup_from_config(cfg)
    demo = generate_demonstration(cfg, 20.0, seed=3)
    files = []
    for k in range(2):
        bank = setup.new_bank()
        rp = Replay(demo, setup.joints, setup.space, setup.coder, setup.params, bank,
                    setup.tick_s, setup.hold_s, setup.bounds, seed=7)
        train(rp, 0.5, 10.0)
        path = tmp_path / f"w{k}.npz"
        learners.save(path, setup, bank, {"seed": 7})
        files.append(path.read_bytes())
    assert files[0] == files[1]
    meta = json.loads(bytes(np.load(tmp_path / "w0.npz")["meta"]).decode())
    assert (meta["tick_s"], meta["action_hold_s"]) == (0.04, 0.075)


async def test_the_daemon_refuses_to_deploy_weights_of_another_tick(tmp_path: Path) -> None:
    path = _saved(tmp_path, _cfg(tmp_path))
    cfg = _cfg(tmp_path, tick_s=0.05)
    arm, emg, glove = fakes_from_config(cfg, person_for(cfg, 0))
    daemon = Daemon(cfg, Devices(arm, emg, glove),
                    RunOptions(mode=Mode.DEPLOY, duration_s=1.0, record_dir=None, weights=path))
    with pytest.raises(StartupError, match=r"w\.npz: trained with daemon\.tick_s = 0\.04 s"):
        await daemon.run()
    assert arm.commands == [] or all(not np.any(c) for _, c in arm.commands)


def test_evaluate_refuses_weights_of_another_hold(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    from daemon.app.cli import main
    from policy.demonstration import write_csv

    path = _saved(tmp_path, _cfg(tmp_path))
    demo = tmp_path / "d.csv"
    write_csv(generate_demonstration(_cfg(tmp_path), 5.0, seed=1), demo)
    conf = tmp_path / "c.toml"
    conf.write_text("[daemon]\naction_hold_s = 0.1\n")
    capsys.readouterr()
    assert main(["evaluate", str(demo), "--weights", str(path), "--config", str(conf)]) == 2
    err = capsys.readouterr().err
    assert "w.npz: trained with daemon.action_hold_s = 0.075 s, this configuration has 0.1 s" \
        in err
    assert "Traceback" not in err



def test_a_normalised_file_records_its_form_and_parameters(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path, update="normalised")
    path = _saved(tmp_path, cfg)
    bank, meta = learners.load(path, learners.setup_from_config(cfg))
    assert meta["update_form"] == UPDATE_FORMS["normalised"]
    hp = meta["hyper_parameters"]
    assert (hp["update"], hp["td_rate"], hp["sigma_max"]) == ("normalised", 0.001, 2.0)
    assert hp["alpha_v"] == pytest.approx(0.5 / 51) and hp["update_form"] == meta["update_form"]
    assert bank.n_learners == 3
    # The paper's files are as they were: no key of the option.
    paper_meta = json.loads(bytes(np.load(_saved(tmp_path, _cfg(tmp_path), "p.npz"))["meta"])
                            .decode())
    assert paper_meta["update_form"] == UPDATE_FORM
    assert "update" not in paper_meta["hyper_parameters"]


@pytest.mark.parametrize("trained, configured", [("paper", "normalised"),
                                                 ("normalised", "paper")])
def test_weights_of_the_other_form_are_refused_naming_both(tmp_path: Path, trained: str,
                                                           configured: str) -> None:
    path = _saved(tmp_path, _cfg(tmp_path, update=trained))
    with pytest.raises(WeightsError) as info:
        learners.load(path, learners.setup_from_config(_cfg(tmp_path, update=configured)))
    msg = str(info.value)
    assert msg.startswith(f"{path}: trained with policy.update = {trained!r} "
                          f"({UPDATE_FORMS[trained]}), this configuration has {configured!r} "
                          f"({UPDATE_FORMS[configured]})"), msg


def test_an_unknown_form_is_refused(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path)
    path = _legacy(tmp_path, cfg, (), update_form="natural: something else")
    with pytest.raises(WeightsError, match=r"legacy\.npz: update form 'natural: something "
                       r"else' is not one this version knows; this configuration has "
                       r"policy\.update = 'paper'"):
        learners.load(path, learners.setup_from_config(cfg))


async def test_learn_mode_learns_online_with_the_normalised_form(tmp_path: Path) -> None:
    """The daemon's per-tick update (`LearnerBank.step` from the controller) runs the form
    the configuration names, and its checkpoint says so."""
    cfg = make_cfg(tmp_path, learning={"learner": "online"}, policy={"update": "normalised"})
    weights = tmp_path / "online.npz"
    daemon, _ = make_daemon(cfg, Mode.LEARN, 2.0, tmp_path, weights=weights)
    summary = await run_with(daemon)
    assert summary.exit_code == 0 and summary.learning_updates > 20
    # Only the normalised kernel keeps TD statistics: its weight grows with every update.
    assert daemon.controller.bank is not None
    assert (daemon.controller.bank.scal[:, TD_W] > 0.01).all()
    setup = learners.setup_from_config(cfg)
    bank, meta = learners.load(weights, setup)
    assert meta["update_form"] == UPDATE_FORMS["normalised"]
    assert np.abs(bank.arrays(setup.params)["w_mu"]).sum() > 0
    with pytest.raises(WeightsError, match=r"trained with policy\.update = 'normalised'"):
        learners.load(weights, learners.setup_from_config(make_cfg(tmp_path)))
