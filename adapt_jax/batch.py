"""The padded, masked batch the model consumes.

Shapes (leading batch axes `...` are optional; the model treats them as batch dims):
  B scenes, A agent slots, Va vectors per agent, L lane slots, Vl vectors per lane,
  F = 128 vector width, T = 30 future steps.
Padding is plain zeros with the mask False; the model never reads padded entries.

A narrow batch (`Batch.narrowed`, `interop.official.collate(..., narrow=True)`) carries only
the columns the official layout fills: agent vectors (..., 10), lane vectors (..., 18), an
eighth of the 128-wide arrays' bytes to collate and copy in. A model with
input_columns="official" reads either kind and computes the same.
"""
from __future__ import annotations

import chex
import numpy as np

VECTOR_WIDTH = 128
# The columns the official vector layout (data/vectorize.py) fills; the others are 0.
# model.input_columns="official" reads only these.
OFFICIAL_AGENT_COLUMNS = (0, 10)  # [start, stop)
OFFICIAL_LANE_COLUMNS = (VECTOR_WIDTH - 18, VECTOR_WIDTH)
NARROW_WIDTHS = (OFFICIAL_AGENT_COLUMNS[1] - OFFICIAL_AGENT_COLUMNS[0],
                 OFFICIAL_LANE_COLUMNS[1] - OFFICIAL_LANE_COLUMNS[0])  # agent, lane vector widths
META_WIDTH = 5
NUM_FUTURE = 30


@chex.dataclass(frozen=True)
class Batch:
    agent_vectors: chex.Array  # (B, A, Va, F) float32
    agent_vector_mask: chex.Array  # (B, A, Va) bool
    lane_vectors: chex.Array  # (B, L, Vl, F) float32
    lane_vector_mask: chex.Array  # (B, L, Vl) bool
    agent_mask: chex.Array  # (B, A) bool: slot holds a real agent
    lane_mask: chex.Array  # (B, L) bool: slot holds a real lane segment
    meta: chex.Array  # (B, A, 5) float32: heading, x, y, pre_x, pre_y of the last vector
    targets: chex.Array  # (B, A, T, 2) float32, normalized frame; 0 where not valid
    target_valid: chex.Array  # (B, A, T) bool
    scored: chex.Array  # (B, A) bool: agents the multi-agent loss/metrics use

    @property
    def shape(self) -> dict[str, int]:
        """The padding budget of this batch: B, A, Va, L, Vl, T."""
        *_, A, Va, _ = self.agent_vectors.shape
        L, Vl = self.lane_vectors.shape[-3:-1]
        B = self.agent_vectors.shape[0] if self.agent_vectors.ndim == 4 else 1
        return dict(B=B, A=A, Va=Va, L=L, Vl=Vl, T=self.targets.shape[-2])

    @property
    def narrow(self) -> bool:
        """Whether the vectors carry only the official columns (agents 10, lanes 18)."""
        return (self.agent_vectors.shape[-1], self.lane_vectors.shape[-1]) == NARROW_WIDTHS

    def narrowed(self) -> "Batch":
        """This batch with only the official columns of its vectors (a copy; itself if narrow).
        Columns outside them must be 0, as the official layout leaves them."""
        if self.narrow:
            return self
        import jax.numpy as jnp

        (a0, a1), (l0, l1) = OFFICIAL_AGENT_COLUMNS, OFFICIAL_LANE_COLUMNS
        xp = np if isinstance(self.agent_vectors, np.ndarray) else jnp
        return self.replace(agent_vectors=xp.array(self.agent_vectors[..., a0:a1]),
                            lane_vectors=xp.array(self.lane_vectors[..., l0:l1]))

    def validate(self) -> "Batch":
        """Asserts the shape contract (vectors 128 wide, or narrow) and that every real input
        is finite."""
        B_ = self.agent_vectors.shape[:-3]
        A, Va, F = self.agent_vectors.shape[-3:]
        L, Vl = self.lane_vectors.shape[-3:-1]
        T = self.targets.shape[-2]
        Fl = NARROW_WIDTHS[1] if self.narrow else F
        if not self.narrow and F != VECTOR_WIDTH:
            raise ValueError(f"Batch: vectors {F} wide, expected {VECTOR_WIDTH} or narrow "
                             f"(agents {NARROW_WIDTHS[0]}, lanes {NARROW_WIDTHS[1]})")
        chex.assert_shape(self.agent_vectors, (*B_, A, Va, F))
        chex.assert_shape(self.agent_vector_mask, (*B_, A, Va))
        chex.assert_shape(self.lane_vectors, (*B_, L, Vl, Fl))
        chex.assert_shape(self.lane_vector_mask, (*B_, L, Vl))
        chex.assert_shape(self.agent_mask, (*B_, A))
        chex.assert_shape(self.lane_mask, (*B_, L))
        chex.assert_shape(self.meta, (*B_, A, META_WIDTH))
        chex.assert_shape(self.targets, (*B_, A, T, 2))
        chex.assert_shape(self.target_valid, (*B_, A, T))
        chex.assert_shape(self.scored, (*B_, A))
        for name in ("agent_vectors", "lane_vectors", "meta", "targets"):
            if not np.all(np.isfinite(np.asarray(getattr(self, name)))):
                raise ValueError(f"Batch.{name} has non-finite values")
        return self


def empty_batch(B: int, A: int, Va: int, L: int, Vl: int, T: int = NUM_FUTURE) -> Batch:
    """An all-padding numpy batch of the given budget (for init and shape planning)."""
    f32, b = np.float32, np.bool_
    return Batch(
        agent_vectors=np.zeros((B, A, Va, VECTOR_WIDTH), f32),
        agent_vector_mask=np.zeros((B, A, Va), b),
        lane_vectors=np.zeros((B, L, Vl, VECTOR_WIDTH), f32),
        lane_vector_mask=np.zeros((B, L, Vl), b),
        agent_mask=np.zeros((B, A), b),
        lane_mask=np.zeros((B, L), b),
        meta=np.zeros((B, A, META_WIDTH), f32),
        targets=np.zeros((B, A, T, 2), f32),
        target_valid=np.zeros((B, A, T), b),
        scored=np.zeros((B, A), b),
    )
