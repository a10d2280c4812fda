"""TensorDict keys shared by the envs, the credit transforms, the models and the training loop.

One place for the key contract: the sim env and the rig env write these, transforms and the
training loop read them. B = envs, N = robots, R = rods, K = obstacle points.
"""

from __future__ import annotations

N_ACTIONS = 4
"""Actions per robot: 0 stay, 1 forward, 2 turn left (CCW), 3 turn right (CW)."""

AGENTS = "agents"
"""Default agent group (one group holding every robot)."""

# Per agent, inside the group sub-TensorDict (batch [B, N]).
OBSERVATION = "observation"  # float32 [B, N, obs]
ACTION = "action"  # int64 [B, N], Categorical(4): 0 stay, 1 forward, 2 left (CCW), 3 right (CW)
REWARD = "reward"  # float32 [B, N, 1]
PRESENT = "present"  # bool [B, N]: robot exists in this world (absent robots are masked out)
TOUCH = "touch"  # bool [B, N]: touching a rod, chain-propagated (MODEL.md §3.5)
ROD_DISTANCE = "rod_distance"  # float32 [B, N]: distance to the nearest rod bead, um
APPLIED_ACTION = "applied_action"  # int64 [B, N]: the action the physics actually ran
# (after malfunctions and the lab-arena override); credit re-simulation uses it
OVERRIDDEN = "overridden"  # bool [B, N]: the lab-arena override superseded the policy
TEAM = "team"  # int64 [B, N]: team (= rod) index in the multi-rod task
TEAM_REWARD = "team_reward"  # float32 [B, N, 1]: the env's own team reward, kept by transforms

# Physical state, at the root (batch [B]). float64, the physics engine's own precision, so that
# a re-simulation from the TensorDict reproduces the env's step exactly.
STATE = "state"
ROBOTS = (STATE, "robots")  # float64 [B, N, 3]: x_um, y_um, theta_rad
RODS = (STATE, "rods")  # float64 [B, R, 3]: X_um, Y_um, phi_rad (centre and axis angle)
TARGET = (STATE, "target")  # float64 [B, 3]: centre and angle of the target segment
OBSTACLES = (STATE, "obstacles")  # float64 [B, K, 2]
SENSE = (STATE, "sense")  # float32 [B, R]: commanded rotation sense per rod (multi-rod)
NOISE_KEY = (STATE, "noise_key")  # int64 [B]: physics noise key of the step that led here

PERFORMANCE = "performance"  # float32 [B, R]: task performance of the step just taken (§4.1)
SUCCESS = "success"  # bool [B, 1]: transport target reached

# Credit statistics written by credit transforms (root, batch [B]).
CREDIT = "credit"


def agent_groups(action_spec) -> tuple[str, ...]:
    """The agent groups of an env, in the env's order: the top-level entries of its (full)
    action spec that hold an ``"action"`` (``("agents",)``, or ``("team0", "team1", ...)``)."""
    nested = set(action_spec.keys(True))
    groups = tuple(k for k in action_spec.keys() if isinstance(k, str) and (k, ACTION) in nested)
    if not groups:
        raise ValueError(f"the action spec holds no agent group with an {ACTION!r} entry: "
                         f"{sorted(map(str, nested))}")
    return groups
