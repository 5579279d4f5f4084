"""Choosing the VLM features that condition the policy.

Glossary: B batch, L sequence tokens, C hidden channels, N+1 entries of ``hidden_states``
(the embedding output, then one per decoder layer), Q action queries.

Two ways of conditioning, as in the paper's feature ablation:

1. Select from the hidden states that a Hugging Face model returns with
   ``output_hidden_states=True`` (a tuple of ``N + 1`` tensors ``[B, L, C]``, embeddings
   first): :func:`select_hidden_states` with ``"last"``, ``"intermediate"`` (an index into that
   tuple) or ``"mean_last_k"``. In ``transformers`` the last entry is taken after the final
   norm (it equals ``last_hidden_state``), the others before it.
2. Learnable action queries (:class:`ActionQueries`): ``Q`` learned embeddings appended to the
   VLM's input sequence; their last-layer states are the conditioning.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import torch
from einops import rearrange
from torch import Tensor, nn
from torch.utils.hooks import RemovableHandle

from geometry.layers.shapes import check_shape

__all__ = ["ActionQueries", "HiddenStateSelector", "select_hidden_states"]

Mode = Literal["last", "intermediate", "mean_last_k"]


def select_hidden_states(
    hidden_states: Sequence[Tensor],
    mode: Mode = "last",
    *,
    index: int | None = None,
    k: int | None = None,
) -> Tensor:
    """Pick the VLM features ``phi_sem [B, L, C]`` from a model's hidden states.

    Args:
        hidden_states: a tuple or list of ``N + 1`` tensors ``[B, L, C]``, the embedding output
            first, as Hugging Face models return with ``output_hidden_states=True``.
        mode: ``"last"`` (the paper's default), ``"intermediate"`` (``hidden_states[index]``)
            or ``"mean_last_k"`` (the mean of the last ``k`` entries, computed in float32).
        index: for ``"intermediate"``: an index into ``hidden_states`` (0 is the embedding
            output, ``i`` the output of layer ``i``, negative counts from the end).
        k: for ``"mean_last_k"``: how many entries, ``1 <= k <= N + 1``.

    Returns:
        ``[B, L, C]`` in the dtype of the hidden states.

    Raises:
        ValueError: on an unknown mode, a missing or out-of-range ``index``/``k``, an argument
            that does not apply to the mode, or hidden states of different shapes.
    """
    if isinstance(hidden_states, Tensor) or not isinstance(hidden_states, Sequence):
        raise ValueError(
            "hidden_states must be the tuple/list of [B, L, C] tensors a model returns with "
            f"output_hidden_states=True; got {type(hidden_states)}"
        )
    count = len(hidden_states)
    if count == 0:
        raise ValueError("hidden_states is empty")
    if mode not in ("last", "intermediate", "mean_last_k"):
        raise ValueError(f"mode must be 'last', 'intermediate' or 'mean_last_k'; got {mode!r}")
    if mode != "intermediate" and index is not None:
        raise ValueError(f"index applies to mode='intermediate' only; got mode={mode!r}")
    if mode != "mean_last_k" and k is not None:
        raise ValueError(f"k applies to mode='mean_last_k' only; got mode={mode!r}")
    if mode == "last":
        chosen = [hidden_states[-1]]
    elif mode == "intermediate":
        if index is None:
            raise ValueError("mode='intermediate' needs index=")
        if not -count <= index < count:
            raise ValueError(f"index must be in [{-count}, {count - 1}]; got {index}")
        chosen = [hidden_states[index]]
    else:
        if k is None:
            raise ValueError("mode='mean_last_k' needs k=")
        if not 1 <= k <= count:
            raise ValueError(f"k must be in [1, {count}]; got {k}")
        chosen = list(hidden_states[count - k :])
    dims = check_shape("hidden_states[-1]", hidden_states[-1], ("B", "L", "C"))
    for i, h in enumerate(chosen):
        check_shape(f"hidden_states[{count - len(chosen) + i}]", h, ("B", "L", "C"), dims)
    if len(chosen) == 1:
        return chosen[0]
    out = torch.stack([h.float() for h in chosen]).mean(dim=0)
    return out.to(chosen[0].dtype)


class HiddenStateSelector(nn.Module):
    """:func:`select_hidden_states` as a module (no parameters), for configs and ``nn.Sequential``.

    Args:
        mode: ``"last"``, ``"intermediate"`` or ``"mean_last_k"``.
        index: for ``"intermediate"``.
        k: for ``"mean_last_k"``.
    """

    def __init__(self, mode: Mode = "last", *, index: int | None = None, k: int | None = None):
        super().__init__()
        if mode == "intermediate" and index is None:
            raise ValueError("mode='intermediate' needs index=")
        if mode == "mean_last_k" and (k is None or k < 1):
            raise ValueError(f"mode='mean_last_k' needs k >= 1; got {k}")
        self.mode, self.index, self.k = mode, index, k

    def forward(self, hidden_states: Sequence[Tensor]) -> Tensor:
        """``hidden_states`` (``N + 1`` x ``[B, L, C]``) -> ``[B, L, C]``."""
        return select_hidden_states(hidden_states, self.mode, index=self.index, k=self.k)

    def extra_repr(self) -> str:
        return f"mode={self.mode!r}, index={self.index}, k={self.k}"


class ActionQueries(nn.Module):
    """``Q`` learnable action queries appended to the VLM input; their outputs condition the policy.

    Two ways to feed them to a VLM:

    - ``inputs_embeds`` (text-only or pre-merged inputs): :meth:`append` concatenates the
      queries after the sequence; :meth:`extract` reads the last ``Q`` positions back.
    - token ids (works with image inputs, whose merging and multimodal RoPE need
      ``input_ids``): :meth:`append_ids` appends ``Q`` placeholder ids, :meth:`attach` hooks
      the model's input embedding so the placeholders' embeddings are replaced by the queries,
      and :meth:`extract` with ``input_ids=`` reads the placeholders' positions back.

    Append after left-padded sequences (``tokenizer.padding_side = "left"``), so the queries sit
    right after the last real token of every sample.

    Args:
        num_queries: number of queries ``Q``.
        dim: channels ``C``, the VLM's hidden size.
        init_std: standard deviation of the normal initialisation.
    """

    def __init__(self, num_queries: int, dim: int, *, init_std: float = 0.02) -> None:
        super().__init__()
        if num_queries < 1:
            raise ValueError(f"num_queries must be >= 1; got {num_queries}")
        self.num_queries, self.dim = num_queries, dim
        self.queries = nn.Parameter(torch.randn(num_queries, dim) * init_std)

    def forward(self, batch_size: int) -> Tensor:
        """The queries for a batch, ``[B, Q, C]``."""
        return self.queries.expand(batch_size, -1, -1)

    def append(
        self, inputs_embeds: Tensor, attention_mask: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Append the queries to ``inputs_embeds [B, L, C]``.

        Args:
            inputs_embeds: ``[B, L, C]`` input embeddings.
            attention_mask: ``[B, L]`` (any dtype, nonzero = valid) or None (all valid).

        Returns:
            ``inputs_embeds [B, L + Q, C]`` and ``attention_mask [B, L + Q]`` (dtype of the
            given mask, ``long`` when None).
        """
        dims = check_shape("inputs_embeds", inputs_embeds, ("B", "L", self.dim))
        batch, length = dims["B"], dims["L"]
        if attention_mask is None:
            attention_mask = torch.ones(
                batch, length, dtype=torch.long, device=inputs_embeds.device
            )
        check_shape("attention_mask", attention_mask, ("B", "L"), dims)
        queries = self(batch).to(inputs_embeds.dtype)
        ones = attention_mask.new_ones(batch, self.num_queries)
        return (
            torch.cat([inputs_embeds, queries], dim=1),
            torch.cat([attention_mask, ones], dim=1),
        )

    def append_ids(
        self, input_ids: Tensor, attention_mask: Tensor | None, token_id: int
    ) -> tuple[Tensor, Tensor]:
        """Append ``Q`` placeholder ``token_id`` s to ``input_ids [B, L]``.

        Returns:
            ``input_ids [B, L + Q]`` and ``attention_mask [B, L + Q]``.
        """
        dims = check_shape("input_ids", input_ids, ("B", "L"))
        if bool((input_ids == token_id).any()):
            raise ValueError(f"input_ids already contain the placeholder token_id {token_id}")
        batch = dims["B"]
        if attention_mask is None:
            attention_mask = torch.ones_like(input_ids)
        check_shape("attention_mask", attention_mask, ("B", "L"), dims)
        placeholders = input_ids.new_full((batch, self.num_queries), token_id)
        return (
            torch.cat([input_ids, placeholders], dim=1),
            torch.cat([attention_mask, attention_mask.new_ones(batch, self.num_queries)], dim=1),
        )

    def attach(self, embedding: nn.Module, token_id: int) -> RemovableHandle:
        """Hook ``embedding`` (e.g. ``model.get_input_embeddings()``) to embed the queries.

        After the hook, every row of ``input_ids`` must hold exactly ``Q`` placeholders (see
        :meth:`append_ids`); their embeddings become the queries, in order. Call
        ``handle.remove()`` to detach.
        """

        def hook(module: nn.Module, args: tuple, output: Tensor) -> Tensor:
            ids = args[0]
            where = ids == token_id  # [B, L]
            counts = where.sum(dim=-1)
            if not bool((counts == self.num_queries).all()):
                raise ValueError(
                    f"each row of input_ids must hold exactly {self.num_queries} placeholder "
                    f"tokens {token_id} (ActionQueries.append_ids); got {counts.tolist()}"
                )
            queries = self(ids.shape[0]).to(output.dtype)
            return output.masked_scatter(where[..., None], queries)

        return embedding.register_forward_hook(hook)

    def extract(
        self,
        hidden_state: Tensor,
        *,
        input_ids: Tensor | None = None,
        token_id: int | None = None,
    ) -> Tensor:
        """The queries' output states ``[B, Q, C]`` from ``hidden_state [B, L + Q, C]``.

        Args:
            hidden_state: ``[B, L + Q, C]`` a layer's output (usually the last).
            input_ids: ``[B, L + Q]`` ids with placeholders (the :meth:`append_ids` path);
                None reads the last ``Q`` positions (the :meth:`append` path).
            token_id: the placeholder id, with ``input_ids``.
        """
        dims = check_shape("hidden_state", hidden_state, ("B", "n", None))
        if dims["n"] < self.num_queries:
            raise ValueError(
                f"hidden_state has {dims['n']} tokens, fewer than num_queries={self.num_queries}"
            )
        if input_ids is None:
            return hidden_state[:, -self.num_queries :]
        if token_id is None:
            raise ValueError("extract(input_ids=...) needs token_id=")
        check_shape("input_ids", input_ids, ("B", "n"), dims)
        where = input_ids == token_id
        if not bool((where.sum(dim=-1) == self.num_queries).all()):
            raise ValueError(f"each row of input_ids must hold {self.num_queries} placeholders")
        return rearrange(hidden_state[where], "(b q) c -> b q c", q=self.num_queries)
