"""The world's configuration: every default of docs/MODEL.md's World, in one place.

A scenario file's `[world...]` tables fill these dataclasses (see tools/scenario.py); each
`validate()` refuses values the model cannot run with, naming the field and what is allowed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from skycell.protocol.config import check

# The version of the world model (docs/MODEL.md) this code implements: 2 brought the a2g channel,
# the level-flight-plus-climb energy, GMM's persistent edge heading and e_ref = largest step energy
# (docs/MODEL.md, "Why model version 2"). A checkpoint records it (WorldConfig.model_fingerprint).
WORLD_MODEL_VERSION = 2
# Steps per episode at most (the paper's are 1500): `--steps 10**12` was accepted, and every
# per-step figure of a run (the ledger's counters, the recording) grows with it.
MAX_STEPS = 1_000_000

Placement = Literal["uniform", "clusters", "blocks", "csv"]
Mobility = Literal["static", "rw", "rwp", "gmm"]


@dataclass
class AreaConfig:
    """The served square and the altitude band (docs/MODEL.md, World)."""

    width: float = 1000.0
    height: float = 1000.0
    h_min: float = 50.0
    h_max: float = 300.0

    def validate(self) -> None:
        check(self.width > 0, "width", self.width, "must be > 0 (metres)")
        check(self.height > 0, "height", self.height, "must be > 0 (metres)")
        check(self.h_min > 0, "h_min", self.h_min, "must be > 0 (metres)")
        check(self.h_max > self.h_min, "h_max", self.h_max, f"must be > h_min = {self.h_min}")


@dataclass
class UAVConfig:
    """Fleet size, start, kinematics and battery (docs/MODEL.md, Kinematics, Energy)."""

    count: int = 8
    initial_altitude: float = 100.0
    d_col: float = 20.0
    xy_step: float = 20.0
    z_step: float = 10.0
    battery_mah: float = 16000.0
    battery_voltage: float = 22.2

    @property
    def battery_j(self) -> float:
        """16 Ah x 22.2 V x 3600 s/h = 1.279 MJ with the defaults."""
        return self.battery_mah / 1000.0 * self.battery_voltage * 3600.0

    def validate(self) -> None:
        check(1 <= self.count <= 1000, "count", self.count, "must be 1..1000")
        check(self.d_col >= 0, "d_col", self.d_col, "must be >= 0 (metres)")
        check(self.xy_step > 0, "xy_step", self.xy_step, "must be > 0 (metres)")
        check(self.z_step > 0, "z_step", self.z_step, "must be > 0 (metres)")
        check(self.battery_mah > 0, "battery_mah", self.battery_mah, "must be > 0")
        check(self.battery_voltage > 0, "battery_voltage", self.battery_voltage, "must be > 0")


# Al-Hourani, Kandeepan, Lardner (IEEE WCL 2014), Table I at 2 GHz: the S-curve's a, b and
# the mean excess losses eta_LoS, eta_NLoS (dB) per environment (docs/MODEL.md, Channel).
A2G_ENVIRONMENTS: dict[str, tuple[float, float, float, float]] = {
    "suburban": (4.88, 0.43, 0.1, 21.0),
    "urban": (9.61, 0.16, 1.0, 20.0),
    "dense-urban": (12.08, 0.11, 1.6, 23.0),
    "highrise-urban": (27.23, 0.08, 2.3, 34.0),
}
Environment = Literal["suburban", "urban", "dense-urban", "highrise-urban"]


@dataclass
class ChannelConfig:
    """Path loss, SINR association (docs/MODEL.md, Channel). dB values are converted once, in the
    world.

    `model`: "a2g" (Al-Hourani's mean air-to-ground loss, the default), "los" (the paper's
    Eq. 1 as printed, free space with exponent `path_loss_exponent`), "disk" (the authors'
    coverage disk, rate from the los SINR). `interference = false` is the interference-free
    variant of any of them. `sample_los` (a2g only) draws LoS per link per step from p_los
    instead of averaging the excess loss.

    `free_range_m` (metres, 3D; 0: none) also requires a user's strongest UAV to be within
    that distance for the user to count as interference-free connected (the `free` flags,
    score_free, fairness_free): under a2g the strongest UAV's interference-free SNR clears
    the threshold everywhere in the paper's area, so without a range those figures cannot
    tell one placement from another. Only MADDPG's training signal reads them, so the
    scenario loader derives it from `agent.maddpg.reward` (tools/scenario.py)."""

    model: Literal["a2g", "los", "disk"] = "a2g"
    environment: Environment = "urban"
    interference: bool = True
    sample_los: bool = False
    tx_power_dbm: float = 20.0
    noise_dbm: float = -130.0
    path_loss_exponent: float = 2.0
    bandwidth_hz: float = 1.0e6
    sinr_threshold_db: float = 5.0
    carrier_hz: float = 2.0e9
    disk_factor: float = 1.21
    free_range_m: float = 0.0

    @property
    def beta(self) -> float:
        """Free-space gain at 1 m, (c / (4 pi f))^2 (~1.42e-4 at 2 GHz)."""
        return (299_792_458.0 / (4.0 * math.pi * self.carrier_hz)) ** 2

    @property
    def a2g(self) -> tuple[float, float, float, float]:
        """(a, b, eta_los_db, eta_nlos_db) of the environment."""
        return A2G_ENVIRONMENTS[self.environment]

    def fingerprint(self) -> dict:
        """What a learner trained on this channel depends on (checkpoints record it)."""
        fp = {"model": self.model, "interference": self.interference}
        if self.model == "a2g":
            fp.update(environment=self.environment, sample_los=self.sample_los)
        if self.free_range_m > 0:  # absent at 0, so the fingerprints of earlier runs still fit
            fp["free_range_m"] = self.free_range_m
        return fp

    def validate(self) -> None:
        renamed = {"sinr": "'los'", "interference-free": "'los' with interference = false"}
        check(
            self.model in ("a2g", "los", "disk"),
            "model",
            self.model,
            "one of 'a2g', 'los', 'disk'"
            + (
                f" (world v1's {self.model!r} is now {renamed[self.model]})"
                if self.model in renamed
                else ""
            ),
        )
        check(
            self.environment in A2G_ENVIRONMENTS,
            "environment",
            self.environment,
            "one of " + ", ".join(repr(e) for e in A2G_ENVIRONMENTS),
        )
        check(self.path_loss_exponent > 0, "path_loss_exponent", self.path_loss_exponent, "> 0")
        check(
            self.model != "a2g" or self.path_loss_exponent == 2.0,
            "path_loss_exponent",
            self.path_loss_exponent,
            "must be 2 with model 'a2g' (free-space loss plus the excess loss); "
            "other exponents go with model 'los'",
        )
        check(self.bandwidth_hz > 0, "bandwidth_hz", self.bandwidth_hz, "must be > 0 (Hz)")
        check(self.carrier_hz > 0, "carrier_hz", self.carrier_hz, "must be > 0 (Hz)")
        check(math.isfinite(self.carrier_hz), "carrier_hz", self.carrier_hz, "must be finite")
        check(self.disk_factor > 1, "disk_factor", self.disk_factor, "must be > 1")
        check(
            math.isfinite(self.free_range_m) and self.free_range_m >= 0,
            "free_range_m",
            self.free_range_m,
            "must be finite and >= 0 (metres; 0: no range)",
        )
        check(
            not self.sample_los or self.model == "a2g",
            "sample_los",
            self.sample_los,
            f"needs model 'a2g' (model {self.model!r} has no LoS probability)",
        )


@dataclass
class EnergyConfig:
    """Rotary-wing propulsion (Zeng et al. 2019; docs/MODEL.md, Energy, on the printed sign and
    climbs).

    "zeng2019": dt P(V_horizontal) + m g max(dh, 0) (level-flight power plus the work of a
    climb; a descent recovers nothing). "paper-eq5": dt P(V_3D) with the printed plus sign."""

    model: Literal["zeng2019", "paper-eq5"] = "zeng2019"
    k0: float = 79.85
    k1: float = 88.63
    k2: float = 0.018
    u_tip: float = 120.0
    v0: float = 4.03
    mass_kg: float = 16.0
    gravity: float = 9.81

    def validate(self) -> None:
        for name in ("k0", "k1", "u_tip", "v0"):
            value = getattr(self, name)
            check(value > 0, name, value, "must be > 0")
        check(self.k2 >= 0, "k2", self.k2, "must be >= 0")
        check(self.mass_kg >= 0, "mass_kg", self.mass_kg, "must be >= 0 (kg)")
        check(self.gravity >= 0, "gravity", self.gravity, "must be >= 0 (m/s^2)")


@dataclass
class UserGroup:
    """A set of ground users placed one way and moving one way (docs/MODEL.md, Ground users)."""

    count: int = 200
    placement: Placement = "uniform"
    mobility: Mobility = "static"
    # clusters: number of Gaussian clusters and their spread (metres)
    clusters: int = 4
    cluster_sigma: float = 60.0
    # csv: a path (relative paths resolve against the scenario file), and what to do with
    # positions outside the area: "scale" min-max normalises into it, "clip" clamps.
    csv_path: str = ""
    csv_fit: Literal["scale", "clip", "none"] = "none"
    # lat,lon files are projected to metres around this origin (degrees; 0,0 = their mean)
    csv_origin_lat: float = 0.0
    csv_origin_lon: float = 0.0

    def validate(self) -> None:
        check(0 <= self.count <= 1_000_000, "count", self.count, "must be 0..1000000")
        check(self.clusters >= 1, "clusters", self.clusters, "must be >= 1")
        check(self.cluster_sigma > 0, "cluster_sigma", self.cluster_sigma, "must be > 0")
        if self.placement == "csv":
            check(
                bool(self.csv_path),
                "csv_path",
                self.csv_path,
                "placement 'csv' needs a path (in the file or --csv PATH)",
            )


@dataclass
class MobilityConfig:
    """Parameters of the three user mobility models (docs/MODEL.md, Ground users); angles in
    radians."""

    speed_max: float = 2.0
    rwp_speed_min: float = 0.1
    rwp_pause_max: float = 30.0
    gmm_alpha: float = 0.75
    gmm_speed_mean: float = 1.0
    gmm_sigma_speed: float = 0.5
    gmm_sigma_dir: float = math.pi / 4
    gmm_edge_fraction: float = 0.1
    # Camp's inward heading persists after the user leaves the band (model version 2); false
    # brings back world v1's fall-back to the initial heading, for comparison only
    gmm_edge_persist: bool = True

    def validate(self) -> None:
        check(self.speed_max > 0, "speed_max", self.speed_max, "must be > 0 (m/s)")
        check(
            0 <= self.rwp_speed_min <= self.speed_max,
            "rwp_speed_min",
            self.rwp_speed_min,
            f"must be in [0, speed_max = {self.speed_max}]",
        )
        check(self.rwp_pause_max >= 0, "rwp_pause_max", self.rwp_pause_max, "must be >= 0 (s)")
        check(0 <= self.gmm_alpha <= 1, "gmm_alpha", self.gmm_alpha, "must be in [0, 1]")
        check(
            0 <= self.gmm_edge_fraction < 0.5,
            "gmm_edge_fraction",
            self.gmm_edge_fraction,
            "must be in [0, 0.5)",
        )


@dataclass
class CommsConfig:
    """Neighbour relations (docs/MODEL.md, Neighbours and telemetry): alive UAVs within range_m,
    nearest first, at most K."""

    range_m: float = 500.0
    max_neighbours: int = 6

    def validate(self) -> None:
        check(self.range_m > 0, "range_m", self.range_m, "must be > 0 (metres)")
        check(0 <= self.max_neighbours <= 64, "max_neighbours", self.max_neighbours, "0..64")


def _default_users() -> list[UserGroup]:
    return [
        UserGroup(count=200, placement="uniform", mobility="static"),
        UserGroup(count=200, placement="blocks", mobility="gmm"),
    ]


@dataclass
class WorldConfig:
    """Everything the hub's world needs; nothing about learning."""

    dt: float = 1.0
    steps: int = 1500
    area: AreaConfig = field(default_factory=AreaConfig)
    uavs: UAVConfig = field(default_factory=UAVConfig)
    channel: ChannelConfig = field(default_factory=ChannelConfig)
    energy: EnergyConfig = field(default_factory=EnergyConfig)
    users: list[UserGroup] = field(default_factory=_default_users)
    mobility: MobilityConfig = field(default_factory=MobilityConfig)
    comms: CommsConfig = field(default_factory=CommsConfig)

    @property
    def n_users(self) -> int:
        return sum(g.count for g in self.users)

    def model_fingerprint(self) -> dict:
        """The world model a learner trained here depends on: the model version
        (WORLD_MODEL_VERSION), the channel and the energy model. Checkpoints record it, so
        evaluating one in another world model is refused by name (docs/MODEL.md)."""
        return {
            "world_model": WORLD_MODEL_VERSION,
            "channel": self.channel.fingerprint(),
            "energy": self.energy.model,
            "gmm_edge_persist": self.mobility.gmm_edge_persist,
        }

    def validate(self) -> None:
        # the sections too, for a config built in code (a scenario file's loader already
        # validated each table and named its path)
        for part in (self.area, self.uavs, self.channel, self.energy, self.mobility, self.comms):
            part.validate()
        check(self.dt > 0, "dt", self.dt, "must be > 0 (seconds)")
        check(1 <= self.steps <= MAX_STEPS, "steps", self.steps, f"must be 1..{MAX_STEPS}")
        check(self.n_users >= 1, "users", self.n_users, "needs at least one user in all groups")
        check(
            self.uavs.initial_altitude >= self.area.h_min
            and self.uavs.initial_altitude <= self.area.h_max,
            "uavs.initial_altitude",
            self.uavs.initial_altitude,
            f"must be within [{self.area.h_min}, {self.area.h_max}]",
        )
