"""A tiny checkpoint that runs OpenVLA's REAL remote code (``configuration_prismatic.py``,
``modeling_prismatic.py``, ``processing_prismatic.py`` from openvla/openvla
``prismatic/extern/hf``, or from a downloaded ``openvla-7b-finetuned-libero-10`` directory).

The project does not ship that code: point ``hf_code_dir`` (the optional test reads
``EARLYWARN_PRISMATIC_HF``) at a directory holding the three files. The checkpoint uses
OpenVLA's own vision configuration (``dinosiglip-vit-so-224px``: fused DINOv2 + SigLIP ViTs,
random weights, ~0.7 B parameters), OpenVLA's image processor (two normalisations,
channel-stacked), and a tiny Llama decoder (Llama-2's vocabulary size, 32000 + 64 padding)
with this project's character tokenizer, "▁" at Llama-2's id 29871 (see ``build.py``). Needs timm 0.9.x and torchvision, as the real model does.
"""
from __future__ import annotations

import importlib.util
import shutil
import sys
from pathlib import Path

from .build import PAD_MULTIPLE, build_tokenizer, norm_stats_entry, register_processor

#: Llama-2's vocabulary size and the id of its "▁" token, which predict_action hard-codes
LLAMA_VOCAB, LLAMA_SPACE_ID = 32000, 29871

FILES = ("configuration_prismatic.py", "modeling_prismatic.py", "processing_prismatic.py")


def _load_package(code_dir: Path, name: str = "_earlywarn_prismatic_hf"):
    """Import the three files as one package (they import each other relatively)."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, code_dir / "__init__.py",
                                                  submodule_search_locations=[str(code_dir)])
    pkg = importlib.util.module_from_spec(spec)
    sys.modules[name] = pkg
    spec.loader.exec_module(pkg)
    return pkg


def build_prismatic_checkpoint(path, hf_code_dir, seed: int = 0, layers: int = 2, hidden: int = 64,
                               intermediate: int = 128, heads: int = 4) -> Path:
    import importlib

    import torch
    from transformers import GenerationConfig

    code = Path(hf_code_dir)
    missing = [f for f in FILES if not (code / f).is_file()]
    if missing:
        raise FileNotFoundError(f"{code} lacks {missing}")
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    stage = path.parent / (path.name + "_code")
    stage.mkdir(exist_ok=True)
    for f in FILES:
        shutil.copyfile(code / f, stage / f)
        shutil.copyfile(code / f, path / f)
    (stage / "__init__.py").write_text("")
    pkg_name = f"_earlywarn_prismatic_{abs(hash(str(stage)))}"
    _load_package(stage, pkg_name)
    cfgmod = importlib.import_module(f"{pkg_name}.configuration_prismatic")
    modmod = importlib.import_module(f"{pkg_name}.modeling_prismatic")
    procmod = importlib.import_module(f"{pkg_name}.processing_prismatic")

    text = dict(vocab_size=LLAMA_VOCAB + PAD_MULTIPLE, hidden_size=hidden, intermediate_size=intermediate,
                num_hidden_layers=layers, num_attention_heads=heads, num_key_value_heads=heads,
                max_position_embeddings=1024, bos_token_id=1, eos_token_id=2, pad_token_id=LLAMA_VOCAB,
                tie_word_embeddings=False)
    cfg = cfgmod.OpenVLAConfig(
        norm_stats={"libero_10_no_noops": norm_stats_entry(seed), "bridge_orig": norm_stats_entry(seed + 1)},
        n_action_bins=256, vision_backbone_id="dinosiglip-vit-so-224px", llm_backbone_id="llama2-7b-pure",
        arch_specifier="no-align+fused-gelu-mlp", use_fused_vision_backbone=True,
        image_resize_strategy="resize-naive", text_config=text, llm_max_length=1024,
        pad_token_id=LLAMA_VOCAB, pad_to_multiple_of=PAD_MULTIPLE)
    cfg.auto_map = {"AutoConfig": "configuration_prismatic.OpenVLAConfig",
                    "AutoModelForVision2Seq": "modeling_prismatic.OpenVLAForActionPrediction"}
    cfg.architectures = ["OpenVLAForActionPrediction"]
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        model = modmod.OpenVLAForActionPrediction(cfg)
        with torch.no_grad():
            g = torch.Generator().manual_seed(seed)
            for p in model.language_model.parameters():      # see build.py: unit-gain decoder
                if p.dim() >= 2:
                    p.copy_(torch.randn(p.shape, generator=g) / p[0].numel() ** 0.5)
            model.language_model.lm_head.weight[:LLAMA_VOCAB - 256].zero_()
            model.language_model.lm_head.weight[LLAMA_VOCAB:].zero_()
    model.save_pretrained(path, safe_serialization=True)
    GenerationConfig(bos_token_id=1, eos_token_id=2, pad_token_id=LLAMA_VOCAB).save_pretrained(path)
    tok = build_tokenizer(LLAMA_VOCAB, LLAMA_SPACE_ID)
    ip = procmod.PrismaticImageProcessor(
        use_fused_vision_backbone=True, image_resize_strategy="resize-naive",
        input_sizes=[(3, 224, 224), (3, 224, 224)], interpolations=["bicubic", "bicubic"],
        means=[(0.485, 0.456, 0.406), (0.5, 0.5, 0.5)], stds=[(0.229, 0.224, 0.225), (0.5, 0.5, 0.5)])
    ip.save_pretrained(path)
    tok.save_pretrained(path)
    register_processor(path, "processing_prismatic", "PrismaticImageProcessor", "PrismaticProcessor")
    return path
