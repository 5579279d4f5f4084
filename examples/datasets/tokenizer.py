"""The instruction tokenizer: a fixed word-level vocabulary, stored in the policy's config.

:class:`InstructionTokenizer` lower-cases, strips punctuation and maps words to ids
(``pad = 0``, ``unk = 1``). Its default vocabulary is every word of Meta-World's instructions
(``examples.envs.metaworld.tasks.INSTRUCTIONS``, data only);
:meth:`InstructionTokenizer.for_collection` adds the words of a collection's own instructions, so a
policy tokenises its tasks the same way in training and in deployment.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any

import torch

from examples.datasets.chunks import task_instructions
from examples.envs.metaworld.tasks import INSTRUCTIONS

__all__ = ["InstructionTokenizer"]


class InstructionTokenizer:
    """Word-level tokenizer: lower case, punctuation stripped, ``pad = 0``, ``unk = 1``.

    Args:
        vocab: the words, ids from 2 in this order; default every word of ``INSTRUCTIONS``,
            sorted, so the same code always builds the same vocabulary.
    """

    PAD = 0
    UNK = 1
    _WORD = re.compile(r"[a-z0-9]+")

    def __init__(self, vocab: Sequence[str] | None = None) -> None:
        if vocab is None:
            words = {w for ps in INSTRUCTIONS.values() for p in ps for w in self.words(p)}
            vocab = sorted(words)
        vocab = list(vocab)
        if len(set(vocab)) != len(vocab):
            raise ValueError("vocab words must be distinct")
        self.vocab = vocab
        self._ids = {w: i + 2 for i, w in enumerate(vocab)}

    @classmethod
    def for_collection(cls, manifest: dict[str, Any]) -> InstructionTokenizer:
        """The default vocabulary plus every word of the collection's own instructions (the
        default itself for a Meta-World collection), sorted."""
        _, instructions = task_instructions(manifest)
        return cls.for_texts([p for ps in instructions.values() for p in ps])

    @classmethod
    def for_texts(cls, texts: Sequence[str]) -> InstructionTokenizer:
        """The default vocabulary plus every word of ``texts``, sorted (the default itself
        when it holds them all)."""
        base = cls()
        words = {w for text in texts for w in cls.words(text)}
        if words <= set(base.vocab):
            return base
        return cls(vocab=sorted(words | set(base.vocab)))

    @classmethod
    def words(cls, text: str) -> list[str]:
        """``"Open the drawer!"`` -> ``["open", "the", "drawer"]``."""
        return cls._WORD.findall(text.lower())

    @property
    def vocab_size(self) -> int:
        return len(self.vocab) + 2

    def encode(
        self, texts: str | Sequence[str], max_len: int | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Token ids ``int64 [B, S]`` and ``mask bool [B, S]`` (True on real tokens).

        ``S = max_len`` (longer texts truncated) or, when None, the longest text (at least 1).
        """
        if isinstance(texts, str):
            texts = [texts]
        if max_len is not None and max_len < 1:
            raise ValueError(f"max_len must be >= 1 or None; got {max_len}")
        toks = [[self._ids.get(w, self.UNK) for w in self.words(t)] for t in texts]
        s = max_len if max_len is not None else max([len(t) for t in toks] + [1])
        ids = torch.full((len(toks), s), self.PAD, dtype=torch.int64)
        for b, t in enumerate(toks):
            t = t[:s]
            ids[b, : len(t)] = torch.tensor(t, dtype=torch.int64)
        return ids, ids != self.PAD

    def decode(self, ids: torch.Tensor) -> list[str]:
        """``ids [B, S]`` -> texts (padding dropped, unknown words as ``<unk>``)."""
        words = ["<pad>", "<unk>", *self.vocab]
        return [" ".join(words[i] for i in row if i != self.PAD) for row in ids.tolist()]

    def to_config(self) -> dict[str, Any]:
        return {"vocab": list(self.vocab)}

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> InstructionTokenizer:
        return cls(vocab=config["vocab"])
