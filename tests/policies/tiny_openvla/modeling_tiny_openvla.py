"""A tiny OpenVLA stand-in (remote code of the test checkpoint), written for this project.

Same module layout as OpenVLA-7B where the ``openvla`` backend and the capture code touch it:

* ``vision_backbone(pixel_values) -> (B, P, vision_dim)`` patch features,
* ``projector(patches) -> (B, P, hidden)``,
* ``language_model``: a ``transformers`` ``LlamaForCausalLM``, so the capture site is
  ``language_model.model.layers[i].mlp.down_proj``,
* ``get_input_embeddings()``, ``norm_stats``, ``generate(input_ids, pixel_values=...)``.

``forward`` follows OpenVLA's contract: with ``pixel_values`` and no cache it inserts the
projected patches after the first (BOS) token embedding; with a one-token ``input_ids`` and a
cache it runs the language model alone. Batch size 1 in generation, as OpenVLA.
"""
from typing import Optional

import torch
from torch import nn
from transformers import AutoModelForCausalLM, PreTrainedModel
from transformers.modeling_outputs import CausalLMOutputWithPast

from .configuration_tiny_openvla import TinyOpenVLAConfig


class TinyVisionBackbone(nn.Module):
    """(B, 3, S, S) -> (B, (S / patch)^2, vision_dim): one strided conv as the patch embedding."""

    def __init__(self, image_size: int, patch_size: int, vision_dim: int):
        super().__init__()
        self.patch = nn.Conv2d(3, vision_dim, kernel_size=patch_size, stride=patch_size)
        self.act = nn.GELU()
        self.embed_dim = vision_dim

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        x = self.act(self.patch(pixel_values))
        return x.flatten(2).transpose(1, 2)


class TinyProjector(nn.Module):
    def __init__(self, vision_dim: int, llm_dim: int):
        super().__init__()
        self.fc1 = nn.Linear(vision_dim, llm_dim)
        self.act_fn1 = nn.GELU()
        self.fc2 = nn.Linear(llm_dim, llm_dim)

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act_fn1(self.fc1(patches)))


class TinyOpenVLAForActionPrediction(PreTrainedModel):
    config_class = TinyOpenVLAConfig
    base_model_prefix = "model"
    _supports_sdpa = True
    _no_split_modules = ["TinyProjector"]

    def __init__(self, config: TinyOpenVLAConfig):
        super().__init__(config)
        self.vision_backbone = TinyVisionBackbone(config.image_size, config.patch_size, config.vision_dim)
        self.projector = TinyProjector(config.vision_dim, config.text_config.hidden_size)
        self.language_model = AutoModelForCausalLM.from_config(
            config.text_config, attn_implementation=config._attn_implementation)
        self.norm_stats = config.norm_stats
        self.post_init()

    def _init_weights(self, module):
        if isinstance(module, (nn.Linear, nn.Conv2d)):
            module.weight.data.normal_(mean=0.0, std=0.1)
            if module.bias is not None:
                module.bias.data.zero_()
        elif isinstance(module, nn.Embedding):
            module.weight.data.normal_(mean=0.0, std=0.1)

    def get_input_embeddings(self):
        return self.language_model.get_input_embeddings()

    def get_output_embeddings(self):
        return self.language_model.get_output_embeddings()

    def forward(self, input_ids: Optional[torch.LongTensor] = None, attention_mask=None,
                pixel_values: Optional[torch.FloatTensor] = None, past_key_values=None,
                use_cache: Optional[bool] = None, return_dict: Optional[bool] = True, **kwargs):
        if input_ids.shape[1] == 1 and past_key_values is not None:
            out = self.language_model(input_ids=input_ids, past_key_values=past_key_values,
                                      use_cache=use_cache, return_dict=True)
        elif pixel_values is not None:
            patches = self.projector(self.vision_backbone(pixel_values))
            tok = self.get_input_embeddings()(input_ids)
            embeds = torch.cat([tok[:, :1], patches, tok[:, 1:]], dim=1)
            mask = None
            if attention_mask is not None:
                ones = attention_mask.new_ones(patches.shape[:2])
                mask = torch.cat([attention_mask[:, :1], ones, attention_mask[:, 1:]], dim=1)
            out = self.language_model(inputs_embeds=embeds, attention_mask=mask, use_cache=use_cache,
                                      return_dict=True)
        else:
            out = self.language_model(input_ids=input_ids, attention_mask=attention_mask,
                                      use_cache=use_cache, return_dict=True)
        return CausalLMOutputWithPast(logits=out.logits, past_key_values=out.past_key_values)

    def prepare_inputs_for_generation(self, input_ids, past_key_values=None, attention_mask=None,
                                      pixel_values=None, **kwargs):
        if input_ids.shape[0] != 1:
            raise ValueError("tiny_openvla: generation supports batch size 1 only")
        if past_key_values is not None:
            input_ids = input_ids[:, -1:]
        return {"input_ids": input_ids, "attention_mask": attention_mask, "pixel_values": pixel_values,
                "past_key_values": past_key_values, "use_cache": kwargs.get("use_cache")}

    def _reorder_cache(self, *args, **kwargs):
        return self.language_model._reorder_cache(*args, **kwargs)
