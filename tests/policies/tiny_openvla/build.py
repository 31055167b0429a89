"""Build a tiny OpenVLA-shaped Hugging Face checkpoint directory, loadable exactly the way the
``openvla`` backend loads the real one::

    AutoModelForVision2Seq.from_pretrained(dir, torch_dtype=..., trust_remote_code=True,
                                           low_cpu_mem_usage=..., local_files_only=True)
    AutoProcessor.from_pretrained(dir, trust_remote_code=True, local_files_only=True)

Like the real ``openvla/openvla-7b-finetuned-libero-10`` directory it holds ``config.json``
with an ``auto_map`` to remote code shipped beside it (here ``configuration_tiny_openvla.py``,
``modeling_tiny_openvla.py``, ``processing_tiny_openvla.py`` instead of ``*_prismatic.py``),
``model.safetensors``, ``generation_config.json``, ``preprocessor_config.json`` (auto_map to the
processor), a fast tokenizer, and ``norm_stats`` in the config (optionally also
``dataset_statistics.json``).

Vocabulary layout mirrors OpenVLA's: a tokenizer of ``BASE_VOCAB`` ids (ids 0/1/2 = unk/BOS/EOS
as in Llama, then single characters, space as "▁"; the rest placeholders), one ``<PAD>`` token
at ``BASE_VOCAB``, and a language-model vocabulary padded by ``pad_to_multiple_of`` = 64, so
``text_config.vocab_size - pad_to_multiple_of`` = ``BASE_VOCAB`` and the last 256 tokenizer ids
are the action bins, as in OpenVLA (32064 - 64 = 32000).
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
CODE_FILES = ("configuration_tiny_openvla.py", "modeling_tiny_openvla.py", "processing_tiny_openvla.py")
BASE_VOCAB = 512
PAD_MULTIPLE = 64


def norm_stats_entry(seed: int = 0) -> dict:
    """One dataset's statistics in OpenVLA's ``dataset_statistics.json`` layout."""
    rng = np.random.default_rng(seed)
    q01 = (-0.2 - rng.uniform(0, 0.8, 6)).round(4).tolist() + [0.0]
    q99 = (0.2 + rng.uniform(0, 0.8, 6)).round(4).tolist() + [1.0]
    return {"action": {"mean": [0.0] * 7, "std": [1.0] * 7, "min": [a - 0.1 for a in q01],
                       "max": [a + 0.1 for a in q99], "q01": q01, "q99": q99,
                       "mask": [True] * 6 + [False]},
            "num_transitions": 1000, "num_trajectories": 10}


def build_tokenizer(base_vocab: int = BASE_VOCAB, space_id: int | None = None):
    """Character-level fast tokenizer: ``<unk>``/``<s>``/``</s>`` = 0/1/2 (as Llama), then "▁"
    (space) and printable ASCII, placeholders up to ``base_vocab``, ``<PAD>`` at ``base_vocab``.
    ``space_id`` moves "▁" to that id (29871 in Llama-2, which upstream's ``predict_action``
    hard-codes)."""
    from tokenizers import Regex, Tokenizer, models, normalizers, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast

    chars = ["\n"] + [chr(i) for i in range(33, 127)]
    if space_id is None:
        chars = ["▁"] + chars
    vocab = {"<unk>": 0, "<s>": 1, "</s>": 2}
    for c in chars:
        vocab[c] = len(vocab)
    inv = {}
    if space_id is not None:
        inv[int(space_id)] = "▁"
    while len(vocab) < base_vocab:
        i = len(vocab)
        vocab[inv.get(i, f"<extra_{i}>")] = i
    vocab["<PAD>"] = base_vocab
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.normalizer = normalizers.Replace(" ", "▁")
    tok.pre_tokenizer = pre_tokenizers.Split(Regex("[\\s\\S]"), behavior="isolated")
    tok.post_processor = processors.TemplateProcessing(single="<s> $A", special_tokens=[("<s>", 1)])
    return PreTrainedTokenizerFast(tokenizer_object=tok, bos_token="<s>", eos_token="</s>",
                                   unk_token="<unk>", pad_token="<PAD>",
                                   model_input_names=["input_ids", "attention_mask"])  # as Llama's


def register_processor(path: Path, module: str, image_cls: str, proc_cls: str) -> None:
    """Point the saved processor and tokenizer configs in ``path`` at the remote-code classes
    ``module.image_cls`` / ``module.proc_cls``, so ``AutoProcessor`` with
    ``trust_remote_code`` loads them."""
    pp = json.loads((path / "preprocessor_config.json").read_text())
    pp.update({"auto_map": {"AutoImageProcessor": f"{module}.{image_cls}",
                            "AutoProcessor": f"{module}.{proc_cls}"},
               "image_processor_type": image_cls, "processor_class": proc_cls})
    (path / "preprocessor_config.json").write_text(json.dumps(pp, indent=2))
    tc = json.loads((path / "tokenizer_config.json").read_text())
    tc["processor_class"] = proc_cls
    (path / "tokenizer_config.json").write_text(json.dumps(tc, indent=2))


def build_tiny_checkpoint(path, seed: int = 0, layers: int = 3, hidden: int = 64, intermediate: int = 128,
                          heads: int = 4, norm_stats: dict | None = None,
                          dataset_statistics: dict | None = None) -> Path:
    """Write the checkpoint directory ``path`` (created); returns it.

    ``norm_stats`` go into ``config.json`` (default: a ``libero_10`` and a ``bridge_orig``
    entry); ``dataset_statistics`` (if given) into ``dataset_statistics.json``, which the
    backend prefers, as upstream's ``get_vla`` does.
    """
    import torch
    from transformers import GenerationConfig

    from .configuration_tiny_openvla import TinyOpenVLAConfig
    from .modeling_tiny_openvla import TinyOpenVLAForActionPrediction
    from .processing_tiny_openvla import TinyImageProcessor

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    if norm_stats is None:
        norm_stats = {"libero_10": norm_stats_entry(seed), "bridge_orig": norm_stats_entry(seed + 1)}
    text = dict(vocab_size=BASE_VOCAB + PAD_MULTIPLE, hidden_size=hidden, intermediate_size=intermediate,
                num_hidden_layers=layers, num_attention_heads=heads, num_key_value_heads=heads,
                max_position_embeddings=512, bos_token_id=1, eos_token_id=2, pad_token_id=BASE_VOCAB,
                tie_word_embeddings=False)
    cfg = TinyOpenVLAConfig(text_config=text, norm_stats=norm_stats, n_action_bins=256,
                            pad_to_multiple_of=PAD_MULTIPLE, pad_token_id=BASE_VOCAB)
    cfg.architectures = ["TinyOpenVLAForActionPrediction"]
    cfg.auto_map = {"AutoConfig": "configuration_tiny_openvla.TinyOpenVLAConfig",
                    "AutoModelForVision2Seq": "modeling_tiny_openvla.TinyOpenVLAForActionPrediction"}
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        model = TinyOpenVLAForActionPrediction(cfg)
    with torch.no_grad():
        # unit-gain random weights everywhere (Llama's own init, std 0.02, makes a tiny random
        # decoder copy its last input token, so every action token would be the same)
        g = torch.Generator().manual_seed(seed)
        for p in model.parameters():
            if p.dim() >= 2:
                fan_in = p[0].numel()
                p.copy_(torch.randn(p.shape, generator=g) / fan_in ** 0.5)
        # an untrained model would mostly pick non-action ids (which OpenVLA's decoding clips to
        # the edge bins); zeroing their output rows makes the greedy tokens land on action bins
        model.language_model.lm_head.weight[:BASE_VOCAB - 256].zero_()
        model.language_model.lm_head.weight[BASE_VOCAB:].zero_()
    model.save_pretrained(path, safe_serialization=True)
    GenerationConfig(bos_token_id=1, eos_token_id=2, pad_token_id=BASE_VOCAB).save_pretrained(path)
    for f in CODE_FILES:
        shutil.copyfile(HERE / f, path / f)
    build_tokenizer().save_pretrained(path)
    TinyImageProcessor(image_size=224).save_pretrained(path)
    register_processor(path, "processing_tiny_openvla", "TinyImageProcessor", "TinyProcessor")
    if dataset_statistics is not None:
        (path / "dataset_statistics.json").write_text(json.dumps(dataset_statistics, indent=2))
    return path
