"""Config of the tiny OpenVLA stand-in (remote code of the test checkpoint).

Shaped like OpenVLA's ``OpenVLAConfig`` where the backend reads it: ``text_config`` (a Llama
config), ``norm_stats``, ``n_action_bins``, ``pad_to_multiple_of``, ``pad_token_id``. Written
for this project's tests; it is copied into a checkpoint directory and loaded through
``trust_remote_code`` the way the real checkpoint's ``configuration_prismatic.py`` is.
"""
from transformers import LlamaConfig, PretrainedConfig


class TinyOpenVLAConfig(PretrainedConfig):
    model_type = "tiny_openvla"

    def __init__(self, text_config=None, norm_stats=None, n_action_bins=256, pad_to_multiple_of=64,
                 pad_token_id=None, image_size=224, patch_size=32, vision_dim=32, **kwargs):
        if isinstance(text_config, LlamaConfig):
            self.text_config = text_config
        else:
            self.text_config = LlamaConfig(**(text_config or {}))
        self.norm_stats = norm_stats
        self.n_action_bins = int(n_action_bins)
        self.pad_to_multiple_of = int(pad_to_multiple_of)
        self.image_size = int(image_size)
        self.patch_size = int(patch_size)
        self.vision_dim = int(vision_dim)
        super().__init__(pad_token_id=pad_token_id, **kwargs)
