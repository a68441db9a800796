"""Strict configuration construction (epidiff.config)."""

from dataclasses import dataclass

import pytest

from epidiff.config import config_or_default, from_dict
from epidiff.errors import ConfigError


@dataclass(frozen=True)
class _Cfg:
    a: int = 1


def test_from_dict_rejects_unknown_keys_and_names_them():
    assert from_dict(_Cfg, {"a": 2}).a == 2
    with pytest.raises(ConfigError, match=r"unknown parameter\(s\) \['b'\]"):
        from_dict(_Cfg, {"b": 3})


def test_config_or_default():
    assert config_or_default(None, _Cfg, "Part") == _Cfg()
    c = _Cfg(5)
    assert config_or_default(c, _Cfg, "Part") is c
    with pytest.raises(ConfigError, match="Part: expected a _Cfg, got dict"):
        config_or_default({"a": 1}, _Cfg, "Part")
