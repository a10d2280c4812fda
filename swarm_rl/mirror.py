"""Mirror image of a trained per-robot policy: reflected cone inputs in, left/right turns swapped out.

Wraps a policy as ``swarm_rl.load_run`` returns it (``("agents", "observation")`` ->
``("agents", "action")``). Reflecting the world across a line maps a robot's view to the reversed
cones and its left turns to right turns, so a policy that turns a rod one way, mirrored, turns it
the other way (the multi-rod demo's commanded senses). Per agent, selected by a mask.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from swarm_rl import keys as K

__all__ = ["ObservationLayout", "MirroredPolicy", "mirror_observation", "swap_turns", "MIRROR_KEY",
           "TURN_LEFT", "TURN_RIGHT"]

TURN_LEFT = 2
"""Action id of a left (CCW, +theta) turn (MODEL.md §1.1)."""
TURN_RIGHT = 3
"""Action id of a right (CW, -theta) turn."""
MIRROR_KEY = (K.AGENTS, "mirror")
"""bool [*, N]: which robots run the mirrored policy (read by :class:`MirroredPolicy`)."""

TrailingInput = Literal["scalar", "pseudoscalar"]


@dataclass(frozen=True)
class ObservationLayout:
    """Where the cone inputs sit in a robot's observation, and what follows them.

    The observation is ``blocks`` blocks of ``cones`` cone values (robots, rod, [target],
    [obstacles]; MODEL.md §3.3), cone 0 of each block the most clockwise (the robot's right),
    then the ``trailing`` non-cone inputs. A reflection sends a bearing alpha to -alpha, and the
    cone edges are symmetric about the heading, so cone k of a block becomes cone K - 1 - k
    (0-based) of the same block.
    """

    cones: int
    """Cones K per block (5 for rotation, 10 for transport)."""
    blocks: int
    """Blocks of K cone values at the start of the observation."""
    trailing: tuple[TrailingInput, ...] = ()
    """Non-cone inputs after the blocks, in order, each declared by how a reflection changes it:
    ``"scalar"`` stays as it is (a distance, a flag); ``"pseudoscalar"`` changes sign (a rotation
    sense, +1 CCW / -1 CW: the multi_rod task's appended sense input is one)."""

    def __post_init__(self) -> None:
        for name in ("cones", "blocks"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"ObservationLayout.{name} must be an int >= 1, got {value!r}")
        if isinstance(self.trailing, str) or not isinstance(self.trailing, (tuple, list)):
            raise TypeError(f"ObservationLayout.trailing must be a tuple of {list(get_args(TrailingInput))}, "
                            f"got {self.trailing!r}")
        bad = [t for t in self.trailing if t not in get_args(TrailingInput)]
        if bad:
            raise ValueError(f"ObservationLayout.trailing entries must be one of "
                             f"{list(get_args(TrailingInput))}, got {bad}")
        object.__setattr__(self, "trailing", tuple(self.trailing))

    @property
    def obs_dim(self) -> int:
        """Observation size: blocks * cones + len(trailing)."""
        return self.blocks * self.cones + len(self.trailing)

    def permutation(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(index (obs_dim,) int64, sign (obs_dim,) float32): mirrored[..., j] = sign[j] * obs[..., index[j]]."""
        k = torch.arange(self.cones)
        cone_index = torch.cat([b * self.cones + (self.cones - 1 - k) for b in range(self.blocks)])
        n_cones = self.blocks * self.cones
        index = torch.cat([cone_index, n_cones + torch.arange(len(self.trailing))])
        sign = torch.tensor([1.0] * n_cones + [-1.0 if t == "pseudoscalar" else 1.0 for t in self.trailing])
        return index, sign


def mirror_observation(obs: torch.Tensor, layout: ObservationLayout) -> torch.Tensor:
    """The observation a robot would have in the mirror image of its world: [*, obs] -> [*, obs].

    Cones reversed within each block, pseudoscalar trailing inputs negated. An involution:
    mirroring twice gives ``obs`` back exactly.
    """
    if obs.shape[-1] != layout.obs_dim:
        raise ValueError(f"observation has {obs.shape[-1]} inputs but the layout {layout} has "
                         f"{layout.obs_dim}")
    index, sign = layout.permutation()
    out = obs.index_select(-1, index.to(obs.device))
    if len(layout.trailing) and (sign < 0).any():
        out = out * sign.to(device=obs.device, dtype=obs.dtype)
    return out


def swap_turns(action: torch.Tensor) -> torch.Tensor:
    """Left and right turns exchanged (2 <-> 3); stay (0) and forward (1) unchanged. Any shape."""
    return torch.where(action == TURN_LEFT, TURN_RIGHT,
                       torch.where(action == TURN_RIGHT, TURN_LEFT, action)).to(action.dtype)


class MirroredPolicy(TensorDictModuleBase):
    """``policy`` run on the mirror image of the world for the robots the mask selects.

    For a selected robot the wrapped policy gets :func:`mirror_observation` of its observation,
    and its action (and logits, when the policy writes them) come back with left and right turns
    swapped: the robot does what the mirror image of the policy's choice in the mirrored world
    would be. The log-probability is unchanged (the swap is a relabelling). Unselected robots get
    the policy as it is. The TensorDict's observation is left as it came.

    ``mask_key``: a bool [*, N] entry of the TensorDict (default :data:`MIRROR_KEY`), so the
    selection can change every step; None mirrors every robot. Sampling draws from torch's global
    generator exactly as the wrapped policy does, so one seed gives the mirrored choices of the
    unwrapped run.
    """

    def __init__(self, policy: TensorDictModuleBase, layout: ObservationLayout, *,
                 mask_key: tuple[str, str] | str | None = MIRROR_KEY,
                 obs_key=(K.AGENTS, K.OBSERVATION), action_key=(K.AGENTS, K.ACTION),
                 logits_key=(K.AGENTS, "logits")) -> None:
        super().__init__()
        if not isinstance(layout, ObservationLayout):
            raise TypeError(f"layout must be an ObservationLayout, got {type(layout).__name__}")
        if not callable(policy) or not hasattr(policy, "out_keys"):
            raise TypeError(f"policy must be a TensorDictModule, got {type(policy).__name__}")
        if action_key not in policy.out_keys:
            raise ValueError(f"policy writes {policy.out_keys}, not the action key {action_key!r}")
        self.policy = policy
        self.layout = layout
        self.mask_key = mask_key
        self.obs_key, self.action_key, self.logits_key = obs_key, action_key, logits_key
        self.in_keys = list(policy.in_keys) + ([mask_key] if mask_key is not None else [])
        self.out_keys = list(policy.out_keys)

    def _mask(self, td: TensorDictBase, obs: torch.Tensor) -> torch.Tensor:
        """bool [*, N] of the robots to mirror."""
        if self.mask_key is None:
            return torch.ones(obs.shape[:-1], dtype=torch.bool, device=obs.device)
        mask = td.get(self.mask_key, None)
        if mask is None:
            raise KeyError(f"MirroredPolicy reads which robots to mirror from {self.mask_key!r}, "
                           "which the TensorDict lacks (or build it with mask_key=None to mirror all)")
        if mask.dtype != torch.bool:
            raise TypeError(f"{self.mask_key!r} must be a bool tensor, got {mask.dtype}")
        if mask.shape != obs.shape[:-1]:
            raise ValueError(f"{self.mask_key!r} must have shape {tuple(obs.shape[:-1])} like the "
                             f"observation's leading dims, got {tuple(mask.shape)}")
        return mask

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.obs_key)
        mask = self._mask(tensordict, obs)
        seen = torch.where(mask[..., None], mirror_observation(obs, self.layout), obs)
        tensordict.set(self.obs_key, seen)
        try:
            out = self.policy(tensordict)
        finally:
            tensordict.set(self.obs_key, obs)
        out.set(self.obs_key, obs)
        out.set(self.action_key, torch.where(mask, swap_turns(out.get(self.action_key)),
                                             out.get(self.action_key)))
        logits = out.get(self.logits_key, None)
        if logits is not None:
            if logits.shape[-1] != 4:
                raise ValueError(f"{self.logits_key!r} must hold the 4 action logits (stay, forward, "
                                 f"left, right), got {logits.shape[-1]}")
            swapped = logits[..., [0, 1, TURN_RIGHT, TURN_LEFT]]
            out.set(self.logits_key, torch.where(mask[..., None], swapped, logits))
        return out
