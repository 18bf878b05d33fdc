"""Rewards, computed by the agent from what it was told (docs/MODEL.md: State and reward, MAD-DDQN,
MADDPG).

DDQN (paper Eq. 9-10): R = U + w + s with
  s = +1, 0, -1 as C_j^t >, =, < C_j^{t-1};
  w = (e^{t-1} - e^t) / (e^t + e^{t-1})  (0 when both energies are ~0, which a flying UAV
      never has, but a guard is cheaper than a NaN in the replay);
  U = +1 when the neighbourhood connectivity C_o rose since the last step, else -1.
C_o is own score plus the scores the neighbours reported (CMAD-DDQN, from fresh telemetry of
the listed neighbours, exactly the set the state uses) or the hub's `neighbourhood_score`
(MAD-DDQN, whose U comes from the environment). The neighbour set may differ between t-1 and
t: C_o at each step is over that step's neighbours, as the paper's "overall connectivity score
of its neighbourhood in the present time-step".

EE-aligned (`agent.reward = "ee"`, docs/MODEL.md, State and reward): a level term, the
neighbourhood's served users per joule,
  r = (C_o / E_o) * e_hover * U / |users|,
where C_o and E_o are the scores and this step's energies summed over the same members (the
agent and the neighbours whose fresh telemetry it holds: CMAD-DDQN; MAD-DDQN, with no
messages, takes the hub's C_o over its listed neighbours and its own energy times their
count). Both sums grow with the members, so their ratio does not reward a crowd; e_hover U /
|users| makes 1 "every member serves its fair share of users at hover power". Its return is
the discounted sum of the neighbourhood's users per joule: the quantity whose sum over the
swarm and the episode is the system's EE up to the users' rates, so a climb (ten hovers of
energy) costs the step's reward ten-fold, hovering in a good place earns every step, and
moving to a better place pays for as long as the UAV stays there.

First-step rule: with nothing to compare with (no earlier observation in this episode) s = 0,
U = -1 and w = 0. A policy keeps its step-0 observation as the baseline (the world reports
energy = dt P(0) there), so the first *transition* of an episode, step 0 -> 1, already compares
against step 0; the rule only bites for an agent whose first observation of an episode is
later than step 0 (joined or restarted mid-episode): it then stores no transition for that
step anyway, and the rule keeps the function total.

MADDPG (Liu et al. 2020, as the paper uses it):
  r = f_t * sum_j c_free_j^t / max(sum_j e_j^t, eps) - 10 [tried to leave] - 1 [alone]
with f_t = obs.fairness_free (the hub's interference-free fairness of step t), c_free_j^t =
the interference-free connectivity score of UAV j in step t (own from the observation, the
others' `score_free` from fresh telemetry) and e_j^t their instantaneous energies. Liu's "delta
coverage" is the coverage accrued during the step, i.e. this step's interference-free count,
and "delta energy" the energy spent in it. "Tried to leave": the move was not executed and
previous position + commanded move lies outside the area (a refusal for a collision or the
altitude band is not penalised). "Alone": no other UAV's telemetry puts it within range_m (3D).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from skycell.agent.config import StateConfig
from skycell.agent.state import fresh_neighbours, is_fresh
from skycell.protocol.messages import Observation, Telemetry

ENERGY_EPS = 1e-9


@dataclass(frozen=True, slots=True)
class Snapshot:
    """What the DDQN reward compares between consecutive steps."""

    score: int
    energy: float
    c_o: int
    e_o: float = 0.0  # energies summed over the members C_o counts (the EE reward)


@dataclass(frozen=True, slots=True)
class RewardTerms:
    u: float
    w: float
    s: float

    @property
    def total(self) -> float:
        return self.u + self.w + self.s


def neighbourhood_score_cmad(obs: Observation, inbox: Mapping[int, Telemetry]) -> int:
    """C_o for CMAD-DDQN: own score plus the scores the neighbours reported this step."""
    return int(obs.score) + sum(int(t.score) for t in fresh_neighbours(obs, inbox))


def neighbourhood_energy_cmad(obs: Observation, inbox: Mapping[int, Telemetry]) -> float:
    """E_o for CMAD-DDQN: own energy plus the energies the neighbours reported this step."""
    return float(obs.energy) + sum(float(t.energy) for t in fresh_neighbours(obs, inbox))


def snapshot(obs: Observation, c_o: int, e_o: float = 0.0) -> Snapshot:
    return Snapshot(score=int(obs.score), energy=float(obs.energy), c_o=int(c_o), e_o=e_o)


@dataclass(frozen=True, slots=True)
class EeTerms:
    """The EE reward of one transition: the neighbourhood's served users per joule, scaled."""

    users_per_joule: float
    scale: float

    @property
    def total(self) -> float:
        return self.users_per_joule * self.scale


def ee_scale(e_hover: float, n_agents: int, n_users: int) -> float:
    """e_hover U / |users|: a neighbourhood whose members each serve |users| / U users at
    hover power scores 1."""
    return e_hover * n_agents / max(n_users, 1)


def ee_reward(cur: Snapshot, scale: float) -> EeTerms:
    """C_o / E_o of the step the transition ended in (0 when nothing was spent: a dead UAV
    alone)."""
    upj = cur.c_o / cur.e_o if cur.e_o > ENERGY_EPS else 0.0
    return EeTerms(users_per_joule=upj, scale=scale)


def ddqn_reward(prev: Snapshot | None, cur: Snapshot) -> RewardTerms:
    """Eq. 9-10 from the previous and the current snapshot (prev None: first-step rule)."""
    if prev is None:
        return RewardTerms(u=-1.0, w=0.0, s=0.0)
    s = float((cur.score > prev.score) - (cur.score < prev.score))
    den = cur.energy + prev.energy
    w = (prev.energy - cur.energy) / den if abs(den) > ENERGY_EPS else 0.0
    u = 1.0 if cur.c_o > prev.c_o else -1.0
    return RewardTerms(u=u, w=w, s=s)


@dataclass(frozen=True, slots=True)
class MaddpgRewardTerms:
    efficiency: float
    left: bool
    alone: bool
    leave_penalty: float = 10.0
    alone_penalty: float = 1.0

    @property
    def total(self) -> float:
        return (
            self.efficiency
            - (self.leave_penalty if self.left else 0.0)
            - (self.alone_penalty if self.alone else 0.0)
        )


def would_leave(
    prev_pos: tuple[float, float, float], move: tuple[float, float, float], cfg: StateConfig
) -> bool:
    x = prev_pos[0] + move[0]
    y = prev_pos[1] + move[1]
    return not (0.0 <= x <= cfg.width and 0.0 <= y <= cfg.height)


def maddpg_reward(
    obs: Observation,
    inbox: Mapping[int, Telemetry],
    prev_pos: tuple[float, float, float] | None,
    move: tuple[float, float, float] | None,
    cfg: StateConfig,
    leave_penalty: float = 10.0,
    alone_penalty: float = 1.0,
    scale: float = 1.0,
) -> MaddpgRewardTerms:
    """MADDPG's own training signal for the transition that ended at `obs` (see module doc).
    `scale` multiplies the efficiency term: 1 for the interference-free reward as it was; the
    coverage-range reward takes the EE reward's unit (ee_scale), so that the penalties weigh
    against steps of a swarm serving its fair share at hover power, not against users per
    joule (about 0.2 a step: one refused move cost 40 such steps)."""
    others = [t for k, t in inbox.items() if k != obs.agent and is_fresh(obs, t)]
    covered = int(obs.score_free) + sum(int(t.score_free) for t in others)
    spent = float(obs.energy) + sum(float(t.energy) for t in others)
    eff = float(obs.fairness_free) * covered / spent * scale if spent > ENERGY_EPS else 0.0
    left = bool(
        not obs.executed
        and prev_pos is not None
        and move is not None
        and would_leave(prev_pos, move, cfg)
    )
    r2 = cfg.range_m * cfg.range_m
    alone = not any(
        sum((a - b) * (a - b) for a, b in zip(t.pos, obs.pos, strict=True)) <= r2 for t in others
    )
    return MaddpgRewardTerms(eff, left, alone, leave_penalty, alone_penalty)
