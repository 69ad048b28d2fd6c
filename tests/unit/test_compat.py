"""The Python 3.10 path of common/compat.py, run on whatever interpreter runs the suite, so it cannot rot."""

from __future__ import annotations

import importlib
import sys
from types import ModuleType

import pytest

import common
import common.compat
import common.config


def _import_without_tomllib(monkeypatch: pytest.MonkeyPatch, name: str) -> ModuleType:
    """A fresh copy of module `name`, imported as on Python 3.10 (no tomllib in the standard library); the modules and
    the `common` package's attributes in use elsewhere come back when monkeypatch undoes."""
    monkeypatch.setitem(sys.modules, "tomllib", None)  # `import tomllib` now raises ModuleNotFoundError
    for mod in ("common.compat", name):
        monkeypatch.delitem(sys.modules, mod, raising=False)
    monkeypatch.setattr(common, "compat", common.compat)
    monkeypatch.setattr(common, "config", common.config)
    return importlib.import_module(name)


def test_compat_is_the_standard_library_parser_where_there_is_one():
    if sys.version_info >= (3, 11):
        import tomllib
    else:
        import tomli as tomllib
    assert common.compat.tomllib is tomllib


def test_config_reads_toml_through_the_tomli_fallback(tmp_path, monkeypatch):
    import tomli  # the [dev] extra installs it on every Python, so this test runs everywhere

    config = _import_without_tomllib(monkeypatch, "common.config")
    assert sys.modules["common.compat"].tomllib is tomli
    assert config.tomllib is tomli

    good = tmp_path / "good.toml"
    good.write_text("[learner]\nbatch_size = 64\n[run]\ntotal_env_steps = 777\n")
    assert config.load_toml(good) == {"learner": {"batch_size": 64}, "run": {"total_env_steps": 777}}
    c = config.resolve(["run", "learner"], None, config.load_toml(good))
    assert (c["learner"].batch_size, c["run"].total_env_steps) == (64, 777)

    bad = tmp_path / "bad.toml"
    bad.write_text("batch_size = \n")
    with pytest.raises(config.ConfigError, match="not valid TOML"):  # tomli's TOMLDecodeError, caught by name
        config.load_toml(bad)

    monkeypatch.undo()
    assert sys.modules["common.config"] is common.config is not config
    assert sys.modules["common.compat"] is common.compat
