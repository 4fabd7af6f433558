"""Shrink LeRobot 0.6.1's PI0 model to arbitrary sizes without touching LeRobot.

`PI0Config` only knows `gemma_2b` / `gemma_300m`, and `PaliGemmaWithExpertModel.__init__`
hard-codes vocab 257152, SigLIP So400m (width 1152, mlp 4304, 27 layers, 16 heads) and the
projection width 2048.  We therefore

* replace `modeling_pi0.get_gemma_config` (LLM / expert widths, depth, heads, head_dim), and
* wrap the two HF model classes that `PaliGemmaWithExpertModel.__init__` instantiates
  (`PaliGemmaForConditionalGenerationWithPiGemma`, `PiGemmaForCausalLM`) so that the HF
  configs LeRobot built are edited (vocab, SigLIP sizes) *before* the modules are created.

Everything else (forward code, masks, embeddings scaling, ...) is LeRobot's/transformers' own.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import lerobot.policies.pi0.modeling_pi0 as modeling_pi0

_ORIG_GET_GEMMA_CONFIG = modeling_pi0.get_gemma_config
_ORIG_PALI = modeling_pi0.PaliGemmaForConditionalGenerationWithPiGemma
_ORIG_EXPERT = modeling_pi0.PiGemmaForCausalLM


@dataclass
class Pi0Sizes:
    vision_width: int = 1152
    vision_layers: int = 27
    vision_heads: int = 16
    vision_mlp: int = 4304
    llm_width: int = 2048
    llm_mlp: int = 16384
    expert_width: int = 1024
    expert_mlp: int = 4096
    layers: int = 18
    head_dim: int = 256
    heads: int = 8
    kv_heads: int = 1
    vocab: int = 257152

    def asdict(self):
        return dataclasses.asdict(self)


REAL_SIZES = Pi0Sizes()


def install(sizes: Pi0Sizes) -> None:
    """Monkeypatch modeling_pi0 so the next PI0Policy(...) is built with `sizes`."""
    if sizes.heads != 8:
        # compute_layer_complete (joint / training path) hard-codes reshape(b, -1, 8 * head_dim)
        raise ValueError("LeRobot's joint forward only works with 8 query heads")

    def get_gemma_config(variant: str):
        if variant == "gemma_2b":
            return modeling_pi0.GemmaConfig(
                width=sizes.llm_width,
                depth=sizes.layers,
                mlp_dim=sizes.llm_mlp,
                num_heads=sizes.heads,
                num_kv_heads=sizes.kv_heads,
                head_dim=sizes.head_dim,
            )
        if variant == "gemma_300m":
            return modeling_pi0.GemmaConfig(
                width=sizes.expert_width,
                depth=sizes.layers,
                mlp_dim=sizes.expert_mlp,
                num_heads=sizes.heads,
                num_kv_heads=sizes.kv_heads,
                head_dim=sizes.head_dim,
            )
        raise ValueError(f"Unknown variant: {variant}")

    def pali_factory(config):
        tc = config.text_config
        tc.vocab_size = sizes.vocab
        config._vocab_size = sizes.vocab  # noqa: SLF001  (LeRobot sets this attribute too)
        config.vocab_size = sizes.vocab
        config.image_token_index = sizes.vocab
        vc = config.vision_config
        vc.hidden_size = sizes.vision_width
        vc.intermediate_size = sizes.vision_mlp
        vc.num_hidden_layers = sizes.vision_layers
        vc.num_attention_heads = sizes.vision_heads
        vc.projection_dim = sizes.llm_width
        config.projection_dim = sizes.llm_width
        config.hidden_size = sizes.llm_width
        return _ORIG_PALI(config=config)

    def expert_factory(config):
        config.vocab_size = sizes.vocab
        return _ORIG_EXPERT(config=config)

    if sizes == REAL_SIZES:
        uninstall()
        return
    modeling_pi0.get_gemma_config = get_gemma_config
    modeling_pi0.PaliGemmaForConditionalGenerationWithPiGemma = pali_factory
    modeling_pi0.PiGemmaForCausalLM = expert_factory


def uninstall() -> None:
    modeling_pi0.get_gemma_config = _ORIG_GET_GEMMA_CONFIG
    modeling_pi0.PaliGemmaForConditionalGenerationWithPiGemma = _ORIG_PALI
    modeling_pi0.PiGemmaForCausalLM = _ORIG_EXPERT
