"""Multi-head attention and the attention block (MHAB) of ADAPT's interaction module.

Scores are (Q/√d_head)·Kᵀ with (1 − mask)·(−10000) added, softmax over keys, dropout on the
probabilities (train only; a hashed mask, see model/dropout.py). The key projection has no
bias (the official checkpoint stores one that is never used; we keep it, untrained, in the
"official" collection so that checkpoints round-trip). A query with at least one real key
gives masked keys exactly 0 probability (exp(-10000) underflows); a query with no real key
(a padded slot, or an agent in a scene without lanes) attends to nothing instead of to
padding: its context is 0.
"""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from adapt_jax.model.dropout import Dropout
from adapt_jax.model.mlp import MLP, Linear, layer_norm
from adapt_jax.model.ops import ops_for

MASK_VALUE = -10000.0


class MultiHeadAttention(nn.Module):
    hidden: int = 128
    num_heads: int = 8
    dropout: float = 0.1
    kernel: bool = False  # the core (scores ... values) and weight gradients in C++ (model.cpu_kernels)

    @nn.compact
    def __call__(self, q_in: jax.Array, kv_in: jax.Array, mask, deterministic: bool = True) -> jax.Array:
        """q_in (..., Q, D), kv_in (..., K, D), mask (..., Q, K) bool -> (..., Q, D); or, with
        `kernel`, packed rows q_in (G, nQ, D), kv_in (G, nK, D) and mask a pair of
        `PackedRows` (queries', keys'): all pairs of one scene attend."""
        H, dh = self.num_heads, self.hidden // self.num_heads
        if self.is_initializing() or self.has_variable("official", "key_bias"):
            self.variable("official", "key_bias", jnp.zeros, (self.hidden,))

        def heads(x):  # (..., N, D) -> (..., N, H, dh)
            return x.reshape(*x.shape[:-1], H, dh)

        def dense(name, use_bias=True):
            return Linear(self.hidden, use_bias, kernel_grad=self.kernel, name=name)

        q = heads(dense("query")(q_in))
        k = heads(dense("key", use_bias=False)(kv_in))
        v = heads(dense("value")(kv_in))
        if isinstance(mask, tuple):  # packed rows: the kernel gives rows without keys 0
            ctx = self._ragged_core(q, k, v, *mask, deterministic).reshape(*q.shape[:-2], self.hidden)
            return dense("last_projection")(ctx)
        has_key = jnp.any(mask, axis=-1)  # (..., Q)
        if self.kernel:
            ctx = self._kernel_core(q, k, v, mask, deterministic)
        else:
            ctx = self._core(q, k, v, mask, has_key, deterministic)
        ctx = ctx.reshape(*ctx.shape[:-2], self.hidden) * has_key[..., None]
        return dense("last_projection")(ctx)

    def _core(self, q, k, v, mask, has_key, deterministic):
        """(..., Q, H, dh), (..., K, H, dh) x 2, (..., Q, K), (..., Q) -> (..., Q, H, dh)."""
        dh = q.shape[-1]
        scores = jnp.einsum("...qhd,...khd->...hqk", q / jnp.sqrt(jnp.asarray(dh, q.dtype)), k)
        m = mask[..., None, :, :].astype(scores.dtype)  # (..., 1, Q, K)
        scores = scores + (1.0 - m) * MASK_VALUE
        probs = jax.nn.softmax(scores, axis=-1)
        # Rows with a real key already have exact zeros at masked keys; rows without one are
        # zeroed on the context (..., Q, D) instead of on the (..., H, Q, K) probabilities.
        self.sow("intermediates", "attention", probs * has_key[..., None, :, None])
        probs = Dropout(self.dropout, name="dropout")(probs, deterministic)
        return jnp.einsum("...hqk,...khd->...qhd", probs, v)

    def _kernel_core(self, q, k, v, mask, deterministic):
        """`_core` in C++ with the same dropout masks (the key the Dropout module would
        draw); the probabilities are not sown."""
        from adapt_jax.model.dropout import hash_seeds

        lead, (Q, H, dh), K = q.shape[:-3], q.shape[-3:], k.shape[-3]
        N = int(np.prod(lead, dtype=np.int64))
        train = not deterministic and self.dropout > 0.0
        seeds = hash_seeds(_DropoutKey(name="dropout")()) if train else jnp.zeros((2,), jnp.uint32)
        ctx = ops_for(True).attention_core(q.reshape(N, Q, H, dh), k.reshape(N, K, H, dh), v.reshape(N, K, H, dh),
                                           jnp.broadcast_to(mask, (*lead, Q, K)).reshape(N, Q, K), seeds,
                                           float(self.dropout), train)
        return ctx.reshape(*lead, Q, H, dh)

    def _ragged_core(self, q, k, v, q_rows, k_rows, deterministic):
        """`_kernel_core` on packed rows, (G, nQ, H, dh), (G, nK, H, dh) x 2 -> (G, nQ, H, dh),
        with the dropout masks of the padded call."""
        from adapt_jax.model.dropout import hash_seeds

        train = not deterministic and self.dropout > 0.0
        seeds = hash_seeds(_DropoutKey(name="dropout")()) if train else jnp.zeros((2,), jnp.uint32)
        return ops_for(True).ragged_attention_core(q, k, v, q_rows.scene, k_rows.scene, q_rows.slot, k_rows.slot,
                                                   seeds, q_rows.scenes, q_rows.pad, k_rows.pad, float(self.dropout),
                                                   train)


class _DropoutKey(nn.Module):
    """Named "dropout" in place of the Dropout module: its key from the "dropout" stream."""

    @nn.compact
    def __call__(self) -> jax.Array:
        return self.make_rng("dropout")


class AttentionBlock(nn.Module):
    """q ← norm1(attn(q, kv) + q); q ← norm2(ffn(q) + q)."""

    hidden: int = 128
    num_heads: int = 8
    dropout: float = 0.1
    kernels: bool = False  # C++ attention core and LayerNorms (model.cpu_kernels)

    @nn.compact
    def __call__(self, query: jax.Array, key_value: jax.Array, mask, deterministic: bool = True) -> jax.Array:
        attn = MultiHeadAttention(self.hidden, self.num_heads, self.dropout, self.kernels,
                                  name="multiheadattention")
        query = layer_norm("norm1", self.kernels)(attn(query, key_value, mask, deterministic) + query)
        ffn = MLP(self.hidden, kernels=self.kernels, name="ffn_layer")
        return layer_norm("norm2", self.kernels)(ffn(query) + query)

