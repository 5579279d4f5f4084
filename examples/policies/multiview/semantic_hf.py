"""A real VLM as the semantic encoder: Qwen2.5-VL / Qwen3-VL hidden states via transformers.

Glossary: B batch, I images per sample (main, optional wrist), S image side, L prompt tokens
(chat markup + instruction + the images' merged patch tokens; the longest prompt of the batch),
C the VLM's hidden size, N decoder layers (``hidden_states`` holds ``N + 1`` entries).

:class:`QwenVLSemanticEncoder` has the contract of
:class:`examples.policies.multiview.semantic.SemanticEncoder`
with the instruction given as text
(``examples.policies.multiview.semantic.build_semantic_encoder("qwen_vl", ...)``
builds it for the policy; this module imports nothing from the policy's modules)::

    images [B, I, 3, S, S] uint8, texts (B strings)
        --chat template (I images, then the instruction) + processor-->
        input_ids / attention_mask [B, L], pixel_values, image_grid_thw
        --model.model (vision tower + language model; no LM head, no cache, no decoding)-->
        hidden_states (N + 1) x [B, L, C] --select_hidden_states--> tokens [B, L, C]

It returns ``(tokens [B, L, C], mask [B, L])``, ``mask`` bool with True = a real prompt token.
The model is fine-tuned through it (gradients flow; the paper uses a small learning rate).

``transformers`` is the ``hf`` extra; this module imports it only in
:meth:`QwenVLSemanticEncoder.from_pretrained`.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from fusion import HiddenStateSelector, select_hidden_states
from fusion.layers import Mode
from geometry.adapters.views import HF_INSTALL
from geometry.layers.masking import zero_masked
from geometry.layers.shapes import check_shape

__all__ = ["QWEN_VL_CHAT_TEMPLATE", "QwenVLSemanticEncoder"]

SUPPORTED_MODEL_TYPES = ("qwen2_vl", "qwen2_5_vl", "qwen3_vl", "qwen3_vl_moe")

# The Qwen-VL chat markup for a conversation of plain turns, used only when neither the caller
# nor the processor provides a template (real checkpoints ship theirs). It renders a user turn
# as ``<|im_start|>user\n<|vision_start|><|image_pad|><|vision_end|>...text<|im_end|>\n``, as
# Qwen3-VL's own template does (no default system prompt).
QWEN_VL_CHAT_TEMPLATE = (
    "{%- for message in messages -%}"
    "{{- '<|im_start|>' + message['role'] + '\\n' -}}"
    "{%- if message['content'] is string -%}{{- message['content'] -}}"
    "{%- else -%}{%- for part in message['content'] -%}"
    "{%- if part['type'] == 'image' -%}{{- '<|vision_start|><|image_pad|><|vision_end|>' -}}"
    "{%- elif part['type'] == 'text' -%}{{- part['text'] -}}{%- endif -%}"
    "{%- endfor -%}{%- endif -%}"
    "{{- '<|im_end|>\\n' -}}"
    "{%- endfor -%}"
    "{%- if add_generation_prompt -%}{{- '<|im_start|>assistant\\n' -}}{%- endif -%}"
)


class QwenVLSemanticEncoder(nn.Module):
    """Qwen2.5-VL / Qwen3-VL hidden states of a chat prompt (images + instruction) as ``phi_sem``.

    Each sample becomes one user turn holding its ``I`` images, in order, then its instruction;
    the processor tokenises the batch (one image placeholder expands to the image's merged patch
    tokens) and pads it to the longest prompt. One forward pass of the base model with
    ``output_hidden_states=True`` gives the ``N + 1`` hidden states, from which
    :func:`fusion.select_hidden_states` picks the features (``"last"``, the paper's default, is
    the post-norm final state, equal to ``last_hidden_state``).

    Only ``model.model`` (vision tower + language model) is kept, as the submodule ``vlm``: the
    LM head is never run, so it costs no compute and is not among this module's parameters (no
    optimizer state for it, no unused parameters under DDP). Modes other than ``"last"`` still
    run all layers; the layers above the chosen ones then get no gradient.

    Padding: ``padding_side="right"`` (default) puts every prompt at positions ``0..len-1`` and
    the padding after it; ``"left"`` right-aligns the prompts (the last real token at ``L - 1``
    in every sample). Both are exact: the attention mask goes to the model, which derives the
    (multimodal) rotary positions from it, so a sample's tokens do not depend on what else is in
    the batch (up to float tolerance). Padded positions of ``tokens`` are set to zero and are
    False in ``mask``.

    Args:
        model: a ``transformers`` ``Qwen2_5_VLForConditionalGeneration`` or
            ``Qwen3VLForConditionalGeneration``, or its base ``...Model`` (Qwen2-VL and
            Qwen3-VL-MoE share the interface and are accepted, but are not tested here).
        processor: the matching processor (``Qwen2VLProcessor`` / ``Qwen3VLProcessor``, e.g.
            ``AutoProcessor.from_pretrained``); its image patch and merge sizes must match the
            model's vision config.
        layer_mode: ``"last"``, ``"intermediate"`` or ``"mean_last_k"``.
        layer_index: for ``"intermediate"``: an index into the ``N + 1`` hidden states (0 is the
            embedding output, negative counts from the end).
        layer_k: for ``"mean_last_k"``: how many of the last hidden states to average.
        num_images: when set, ``images`` must hold exactly this many images per sample.
        padding_side: ``"right"`` or ``"left"`` (see above).
        add_generation_prompt: end each prompt with the assistant header, as for generation.
        chat_template: a Jinja chat template; None uses the processor's, else
            :data:`QWEN_VL_CHAT_TEMPLATE`.

    Attributes:
        out_dim: ``C``, the language model's hidden size (``context_dim`` for the head).
    """

    def __init__(
        self,
        model: nn.Module,
        processor: Any,
        *,
        layer_mode: Mode = "last",
        layer_index: int | None = None,
        layer_k: int | None = None,
        num_images: int | None = None,
        padding_side: str = "right",
        add_generation_prompt: bool = False,
        chat_template: str | None = None,
    ) -> None:
        super().__init__()
        config = getattr(model, "config", None)
        model_type = getattr(config, "model_type", None)
        if model_type not in SUPPORTED_MODEL_TYPES:
            raise ValueError(
                f"model must be a transformers Qwen-VL model ({', '.join(SUPPORTED_MODEL_TYPES)}); "
                f"got {type(model).__name__} with model_type {model_type!r}"
            )
        if not callable(processor) or not hasattr(processor, "apply_chat_template"):
            raise ValueError(f"processor must be a transformers processor; got {type(processor)}")
        if padding_side not in ("right", "left"):
            raise ValueError(f"padding_side must be 'right' or 'left'; got {padding_side!r}")
        if num_images is not None and num_images < 1:
            raise ValueError(f"num_images must be >= 1 or None; got {num_images}")
        _check_processor_matches(processor, config)
        text_config = getattr(config, "text_config", config)
        self.out_dim = int(text_config.hidden_size)
        self.num_layers = int(text_config.num_hidden_layers)
        # validate the selection now, against the model's N + 1 hidden states
        select_hidden_states(
            (torch.empty(1, 1, 1),) * (self.num_layers + 1),
            layer_mode,
            index=layer_index,
            k=layer_k,
        )
        self.vlm = model.model if hasattr(model, "lm_head") else model
        self.select = HiddenStateSelector(layer_mode, index=layer_index, k=layer_k)
        self.processor = processor
        self.num_images = num_images
        self.padding_side = padding_side
        self.add_generation_prompt = add_generation_prompt
        self.chat_template = (
            chat_template or getattr(processor, "chat_template", None) or QWEN_VL_CHAT_TEMPLATE
        )

    @classmethod
    def from_pretrained(
        cls,
        local_path: str | os.PathLike,
        *,
        layer_mode: Mode = "last",
        layer_index: int | None = None,
        layer_k: int | None = None,
        dtype: torch.dtype | None = None,
        device: str | torch.device | None = None,
        attn_implementation: str | None = None,
        processor_kwargs: dict[str, Any] | None = None,
        **kwargs: Any,
    ) -> QwenVLSemanticEncoder:
        """Load a model and its processor from a local checkpoint folder (no download).

        Args:
            local_path: a local copy of e.g. ``Qwen/Qwen3-VL-4B-Instruct``.
            layer_mode: see the class.
            layer_index: see the class.
            layer_k: see the class.
            dtype: e.g. ``torch.bfloat16`` (None: the checkpoint's default loading dtype).
            device: where to move the model.
            attn_implementation: e.g. ``"sdpa"`` or ``"flash_attention_2"``.
            processor_kwargs: for ``AutoProcessor.from_pretrained`` (e.g. ``min_pixels`` /
                ``max_pixels``, which set the number of tokens per image).
            **kwargs: for the constructor (``num_images``, ``padding_side``, ...).

        Raises:
            ImportError: when transformers is missing, saying to install the ``hf`` extra.
        """
        try:
            import transformers
        except ImportError as err:
            raise ImportError(f"QwenVLSemanticEncoder needs transformers: {HF_INSTALL}") from err
        model_kwargs: dict[str, Any] = {"local_files_only": True}
        if dtype is not None:
            model_kwargs["dtype"] = dtype
        if attn_implementation is not None:
            model_kwargs["attn_implementation"] = attn_implementation
        model = transformers.AutoModelForImageTextToText.from_pretrained(
            str(local_path), **model_kwargs
        )
        processor = transformers.AutoProcessor.from_pretrained(
            str(local_path), local_files_only=True, **(processor_kwargs or {})
        )
        encoder = cls(
            model,
            processor,
            layer_mode=layer_mode,
            layer_index=layer_index,
            layer_k=layer_k,
            **kwargs,
        )
        return encoder if device is None else encoder.to(device)

    # ------------------------------------------------------------------ inputs

    def prompts(self, num_images: int, texts: Sequence[str]) -> list[str]:
        """The chat prompt of each sample: one user turn with ``num_images`` images, then the
        text (image placeholders not yet expanded to patch tokens)."""
        images = [{"type": "image"}] * num_images
        return [
            self.processor.apply_chat_template(
                [{"role": "user", "content": [*images, {"type": "text", "text": text}]}],
                chat_template=self.chat_template,
                tokenize=False,
                add_generation_prompt=self.add_generation_prompt,
            )
            for text in texts
        ]

    def prepare_inputs(self, images: Tensor, texts: Sequence[str]) -> dict[str, Tensor]:
        """The model inputs for a batch: ``input_ids`` and ``attention_mask`` ``[B, L]``,
        ``pixel_values`` and ``image_grid_thw`` (and ``mm_token_type_ids`` where the processor
        makes them), on the model's device, ``pixel_values`` in its dtype.

        Args:
            images: ``[B, I, 3, S, S]`` uint8.
            texts: ``B`` instructions.

        Raises:
            ValueError: on a wrongly shaped or typed ``images`` or ``texts``.
        """
        spec = ("B", "I" if self.num_images is None else self.num_images, 3, "S", "S")
        dims = check_shape("images", images, spec)
        if images.dtype != torch.uint8:
            raise ValueError(f"images must be uint8 in 0..255; got dtype {images.dtype}")
        if images.shape[1] < 1:
            raise ValueError(f"images must hold at least one image per sample; got {images.shape}")
        if (
            isinstance(texts, str)
            or not isinstance(texts, Sequence)
            or not all(isinstance(t, str) for t in texts)
        ):
            raise ValueError(f"texts must be a list of {dims['B']} strings; got {texts!r}")
        if len(texts) != dims["B"]:
            raise ValueError(
                f"texts must hold one instruction per sample (B={dims['B']}); got {len(texts)}"
            )
        batch = self.processor(
            text=self.prompts(images.shape[1], texts),
            images=[list(sample) for sample in images],
            padding=True,
            padding_side=self.padding_side,
            return_tensors="pt",
        )
        param = next(self.vlm.parameters())
        inputs = {k: v.to(param.device) for k, v in batch.items() if isinstance(v, Tensor)}
        inputs["pixel_values"] = inputs["pixel_values"].to(param.dtype)
        return inputs

    # ------------------------------------------------------------------ forward

    def forward(self, images: Tensor, texts: Sequence[str]) -> tuple[Tensor, Tensor]:
        """Semantic tokens of a batch.

        Args:
            images: ``[B, I, 3, S, S]`` uint8 (the processor resizes them to its patch grid).
            texts: ``B`` instructions.

        Returns:
            ``tokens [B, L, C]`` in the model's dtype (zeros at padded positions) and
            ``mask [B, L]`` bool, True = valid.
        """
        inputs = self.prepare_inputs(images, texts)
        out = self.vlm(**inputs, output_hidden_states=True, use_cache=False, return_dict=True)
        mask = inputs["attention_mask"].bool()
        return zero_masked(self.select(out.hidden_states), mask), mask

    def extra_repr(self) -> str:
        return (
            f"out_dim={self.out_dim}, num_layers={self.num_layers}, "
            f"padding_side={self.padding_side!r}, num_images={self.num_images}"
        )


def _check_processor_matches(processor: Any, config: Any) -> None:
    """The processor's patching must be the vision tower's, or the model fails deep inside."""
    image_processor = getattr(processor, "image_processor", None)
    vision = getattr(config, "vision_config", None)
    if image_processor is None or vision is None:
        raise ValueError("processor needs an image_processor and model a vision_config")
    for proc_name, model_name in (
        ("patch_size", "patch_size"),
        ("merge_size", "spatial_merge_size"),
        ("temporal_patch_size", "temporal_patch_size"),
    ):
        got, want = getattr(image_processor, proc_name, None), getattr(vision, model_name, None)
        if got is not None and want is not None and got != want:
            raise ValueError(
                f"processor.image_processor.{proc_name} is {got} but the model's "
                f"vision_config.{model_name} is {want}: use the checkpoint's own processor"
            )
