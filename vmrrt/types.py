"""Shared types: the model-free scene spec, measurement pytrees and reason flags.

Dimension names, used in every docstring's shape column:

  nq    controlled joints (4 for the WAM: J1-J4 move the forearm camera)
  nt    target points (4); ns = 2 * nt target coordinates
  nob   obstacle points (8 box corners); no = 2 * nob obstacle coordinates
  npts  nt + nob points; ny = 2 * npts measured coordinates
  B     batch (samples, edges, rollouts); kernels are written for one example
        and batched with ``jax.vmap`` unless their docstring says otherwise.

Layout of a measurement ``y`` (ny,): target points first, then obstacle points,
each point as (u, v) pixels, u to the right, v down (row 0 at the top):
``y = (u_t0, v_t0, u_t1, v_t1, ..., u_o0, v_o0, ...)``. A coordinate pair is NaN
when the camera does not deliver that point.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
from typing import Callable

import jax
import numpy as np


Observer = Callable[[jax.Array, jax.Array], jax.Array]
"""The planning side's camera: ``(key, q (B, nq)) -> y (B, ny)``, delivered readings only (NaN where
a point is not delivered). The simulated world's ``World.observer()`` is one; a real camera is another."""


def as_pytree(observer) -> jax.tree_util.Partial:
    """A JAX observer as a pytree (``jax.tree_util.Partial``): its bound arrays (a world's scene numbers, noise and
    outlier ratio) are traced arguments of the programs it is passed to, its function their compilation key."""
    return observer if isinstance(observer, jax.tree_util.Partial) else jax.tree_util.Partial(observer)


def _static(default=dataclasses.MISSING):
    return dataclasses.field(default=default, metadata=dict(static=True))


@dataclasses.dataclass(frozen=True)
class Spec:
    """What the planning side may know about a scene: the robot's data sheet and camera size.

    Hashable and static (usable as a ``jit`` static argument). It holds no
    intrinsics, no kinematics and no geometry of target or obstacle.

    Attributes:
      q_low:      lower joint limits of the controlled joints, rad     (nq,)
      q_high:     upper joint limits, rad                              (nq,)
      image_size: (width, height) of the image in pixels
      ntarget:    number of target points nt
      nobstacle:  number of obstacle points nob
    """

    q_low: tuple[float, ...]
    q_high: tuple[float, ...]
    image_size: tuple[int, int]
    ntarget: int
    nobstacle: int

    def __post_init__(self):
        if len(self.q_low) != len(self.q_high):
            raise ValueError(f"q_low has {len(self.q_low)} entries but q_high has {len(self.q_high)}")
        if any(lo >= hi for lo, hi in zip(self.q_low, self.q_high)):
            raise ValueError(f"joint limits must satisfy q_low < q_high, got {self.q_low} and {self.q_high}")
        if self.ntarget < 1:
            raise ValueError(f"a scene needs at least one target point, got {self.ntarget}")

    @property
    def nq(self) -> int:
        return len(self.q_low)

    @property
    def ns(self) -> int:
        return 2 * self.ntarget

    @property
    def no(self) -> int:
        return 2 * self.nobstacle

    @property
    def npts(self) -> int:
        return self.ntarget + self.nobstacle

    @property
    def ny(self) -> int:
        return 2 * self.npts

    @property
    def limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(q_low, q_high) as float arrays (nq,), (nq,)."""
        return np.asarray(self.q_low, float), np.asarray(self.q_high, float)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Observation:
    """One batch of camera readings with the world's grading labels (``World.observe``).

    Attributes:
      y:                delivered readings, NaN where not visible      (B, ny)
      visible:          point delivered (in front, in image, unoccluded) (B, npts)
      corrupted_points: point replaced by an outlier                   (B, npts)
      corrupted:        the measurement holds at least one outlier     (B,)
    """

    y: jax.Array
    visible: jax.Array
    corrupted_points: jax.Array
    corrupted: jax.Array


class Reason(enum.IntFlag):
    """Why a visual-motor point (or edge) is occupied space. 0 means free.

    JOINT_LIMIT: a joint is within the safety margin of its limit.
    FOV:         a target point is within the pixel margin of the image border, or outside.
    OCCLUSION:   the target's image hull is within the pixel margin of the obstacle's hull,
                 or fewer than 3 obstacle points are delivered (occlusion cannot be decided).
    MISSING:     a target reading is not delivered (NaN).
    SINGULAR:    the local Jacobian's smallest singular value is below its threshold.
    OUTLIER:     the sample's own measurement was rejected by the robust fit (the planner's rejection
                 statistics; the point checks never set it).
    """

    JOINT_LIMIT = 1
    FOV = 2
    OCCLUSION = 4
    MISSING = 8
    SINGULAR = 16
    OUTLIER = 32

    @classmethod
    def describe(cls, bits: int) -> str:
        """'FOV|OCCLUSION' for a bit set, 'FREE' for 0."""
        return _describe(cls, int(bits))


@functools.lru_cache(maxsize=256)
def _describe(cls, bits: int) -> str:
    names = [m.name for m in cls if bits & m.value]
    return "|".join(names) if names else "FREE"


__all__ = ["Spec", "Observation", "Observer", "Reason", "as_pytree"]
