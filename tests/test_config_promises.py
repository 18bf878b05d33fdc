"""Parameters that were accepted and never read are gone, so passing one is an error."""

from __future__ import annotations

import pytest

from skycell.hub.world import World
from skycell.protocol.config import ConfigError, from_mapping
from skycell.protocol.swarm import SwarmConfig
from skycell.tools import scenario as sc


def test_the_world_takes_no_device():
    # the world is numpy on the CPU; a device argument used to be accepted and dropped
    cfg = sc.load("paper-gmm", ["uavs.count=2", "steps=2"]).world
    with pytest.raises(TypeError, match="device"):
        World(cfg, [0], device="cuda")
    assert World(cfg, [0]).reset().pos.shape[:2] == (1, 2)


def test_swarm_config_has_no_transport():
    # which transport runs is the command's choice (`skycell up --transport`), not the file's
    with pytest.raises(ConfigError) as e:
        from_mapping(SwarmConfig, {"transport": "local"})
    assert e.value.field == "transport" and "key_prefix" in e.value.allowed
