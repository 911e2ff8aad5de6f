"""deploy/slearn.toml documents every default, and every service accepts it as it is."""

import argparse
import tomllib
from pathlib import Path

import pytest

from slearn.services import settings

FILE = Path(__file__).resolve().parents[1] / "deploy" / "slearn.toml"


def test_committed_settings_file_is_the_generated_one():
    assert FILE.read_text() == settings.render(), "run `slearn settings --out deploy/slearn.toml`"


def test_defaults_are_the_papers_numbers():
    d = tomllib.loads(FILE.read_text())
    assert d["library"]["max_length"] == 7 and d["library"]["threshold"] == 0.93
    assert d["curriculum"] == {**d["curriculum"], "alpha": 0.0025, "n_t": 5, "window": 100, "p_max": 100.0}
    assert d["world"]["n_magnitudes"] == 33 and d["world"]["max_moves"] == 10
    assert d["world"]["block_jitter"] == 0.2


@pytest.mark.parametrize("module", ["slearn.services.runner_serial", "slearn.services.engine.service", "slearn.services.planner.service"])
def test_every_service_accepts_the_file(module, tmp_path):
    import importlib

    mod = importlib.import_module(module)
    p = argparse.ArgumentParser()
    mod.add_arguments(p)
    if module == "slearn.services.runner_serial":
        cfg = mod.config_from_args(p.parse_args(["--settings", str(FILE), "--world", "arm"]))
        assert cfg.library.max_length == 7
    elif module == "slearn.services.engine.service":
        cfg = mod.config_from_args(p.parse_args(["--settings", str(FILE)]))
        assert cfg.library.threshold == 0.93 and cfg.data_dir == "runs/engine"
    else:
        from slearn.services.world.arm import ArmConfig
        from slearn.shared import config

        data = config.load(FILE)
        assert config.build(ArmConfig, data["world"], "world") == ArmConfig()
