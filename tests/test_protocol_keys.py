"""Key expressions: short, under a configurable prefix, and parsed back."""

from __future__ import annotations

import pytest

from skycell.protocol import keys
from skycell.protocol.keys import Keys


def test_default_keys():
    k = Keys()
    assert (k.obs(3), k.action(3), k.telemetry(5), k.join(), k.end(), k.live(2)) == (
        "sc/o/3",
        "sc/a/3",
        "sc/t/5",
        "sc/j",
        "sc/e",
        "sc/l/2",
    )
    assert k.welcome("ab12") == "sc/w/ab12"
    assert k.all_actions() == "sc/a/**"
    assert keys.telemetry(5) == "sc/t/5" and keys.obs(1, prefix="x") == "x/o/1"


def test_prefix_and_parse():
    k = Keys("swarm2")
    assert k.action(11) == "swarm2/a/11"
    assert k.agent_of("swarm2/a/11", "a") == 11
    assert k.agent_of("swarm2/a/011", "a") is None
    assert k.agent_of("sc/a/11", "a") is None
    assert k.agent_of("swarm2/a/x", "a") is None
    assert k.agent_of("swarm2/t/4", "a") is None


@pytest.mark.parametrize("bad", ["", "a/", "/a", "a*", "a/**", "a b"])
def test_bad_prefix(bad):
    with pytest.raises(ValueError):
        Keys(bad)


@pytest.mark.parametrize("bad", [-1, True, 1.0, "3"])
def test_bad_ids(bad):
    with pytest.raises(ValueError):
        Keys().obs(bad)


@pytest.mark.parametrize("bad", ["", "a/b", "*", "x" * 65, "a$"])
def test_bad_session(bad):
    with pytest.raises(ValueError):
        Keys().welcome(bad)
