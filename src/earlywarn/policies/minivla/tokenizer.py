"""The project's own tokenizer (no hub): words of the LIBERO instructions + 256 action tokens.

Layout of the vocabulary (``V = tokenizer.vocab_size``)::

    0 <pad>  1 <unk>  2 <s>  3 </s>  4 .. V-257  words (sorted)  V-256 .. V-1  <a000> .. <a255>

so, as in OpenVLA, the 256 action bins occupy the LAST 256 ids. Bin ``b`` of a value in
[-1, 1] is ``floor((x + 1) / 2 * 256)`` clipped to [0, 255]; its token id is ``V - 256 + b``; the
de-binned value is the bin centre ``-1 + (b + 0.5) * 2 / 256`` (so a round trip errs by at most
1/256).

Built with the ``tokenizers`` library (WordLevel model, lower-casing normaliser, whitespace +
punctuation pre-tokeniser); serialised as the library's JSON string, which the checkpoint keeps.
"""
from __future__ import annotations

import json
import re
from typing import Iterable, Sequence

import numpy as np

N_BINS = 256
SPECIALS = ("<pad>", "<unk>", "<s>", "</s>")
PAD_ID, UNK_ID, BOS_ID, EOS_ID = 0, 1, 2, 3

#: OpenVLA's prompt, with the instruction lower-cased inside
PROMPT_TEMPLATE = "In: What action should the robot take to {instruction}?\nOut:"

LIBERO_SUITES = ("libero_10", "libero_90", "libero_spatial", "libero_object", "libero_goal")

_WORD = re.compile(r"\w+|[^\w\s]")


def libero_instructions(suites: Sequence[str] = LIBERO_SUITES) -> list[str]:
    """Language instructions of every task of the given LIBERO suites (needs ``libero``)."""
    from libero.libero import benchmark

    out = []
    bd = benchmark.get_benchmark_dict()
    for s in suites:
        bm = bd[s]()
        out.extend(bm.get_task(i).language for i in range(bm.n_tasks))
    return out


def action_to_bins(x: np.ndarray) -> np.ndarray:
    """Values in [-1, 1] (any shape, clipped) → bin indices 0..255 (int64, same shape)."""
    x = np.clip(np.asarray(x, dtype=np.float64), -1.0, 1.0)
    return np.clip(np.floor((x + 1.0) * (N_BINS / 2.0)), 0, N_BINS - 1).astype(np.int64)


def bins_to_action(b: np.ndarray) -> np.ndarray:
    """Bin indices 0..255 → bin centres in (-1, 1) (float64)."""
    b = np.clip(np.asarray(b, dtype=np.int64), 0, N_BINS - 1)
    return -1.0 + (b + 0.5) * (2.0 / N_BINS)


class ProjectTokenizer:
    """Word-level tokenizer of the LIBERO instructions with OpenVLA-style action tokens.

    Parameters
    ----------
    texts : instructions (and any extra text) whose words form the vocabulary; the prompt
        template's words are always included.

    Use :meth:`from_json` to restore one from :meth:`to_json`.
    """

    def __init__(self, texts: Iterable[str] | None = None, *, _tok=None):
        from tokenizers import Tokenizer, normalizers, pre_tokenizers
        from tokenizers.models import WordLevel

        if _tok is None:
            words = set()
            for t in list(texts or []) + [PROMPT_TEMPLATE.format(instruction="")]:
                words.update(_WORD.findall(t.lower()))
            vocab = {s: i for i, s in enumerate(SPECIALS)}
            for w in sorted(words):
                vocab[w] = len(vocab)
            for b in range(N_BINS):
                vocab[f"<a{b:03d}>"] = len(vocab)
            _tok = Tokenizer(WordLevel(vocab=vocab, unk_token="<unk>"))
            _tok.normalizer = normalizers.Lowercase()
            _tok.pre_tokenizer = pre_tokenizers.Sequence(
                [pre_tokenizers.Whitespace(), pre_tokenizers.Punctuation()])
        self._tok = _tok
        self.vocab_size = int(_tok.get_vocab_size())
        self.action_offset = self.vocab_size - N_BINS
        if _tok.token_to_id("<a000>") != self.action_offset or _tok.token_to_id("<a255>") != self.vocab_size - 1:
            raise ValueError("tokenizer: action tokens are not the last 256 ids")

    # -- text ------------------------------------------------------------------------
    def encode(self, text: str) -> list[int]:
        """Text → word ids (no special tokens)."""
        return list(self._tok.encode(text, add_special_tokens=False).ids)

    def decode(self, ids: Sequence[int]) -> str:
        """Word ids → space-joined lower-case words (special and action tokens dropped)."""
        keep = [int(i) for i in ids if len(SPECIALS) <= int(i) < self.action_offset]
        return " ".join(self._tok.id_to_token(i) for i in keep)

    def prompt_ids(self, instruction: str) -> list[int]:
        """``<s>`` + ids of OpenVLA's prompt around ``instruction`` (the image patches go
        between ``<s>`` and the prompt in the model)."""
        return [BOS_ID] + self.encode(PROMPT_TEMPLATE.format(instruction=instruction.lower()))

    # -- actions ---------------------------------------------------------------------
    def action_to_token_ids(self, x: np.ndarray) -> np.ndarray:
        """Normalised actions in [-1, 1], shape (..., 7) → token ids, same shape."""
        return action_to_bins(x) + self.action_offset

    def token_ids_to_action(self, ids: np.ndarray) -> np.ndarray:
        """Action token ids → bin-centre values in (-1, 1) (ids outside the action range clip)."""
        return bins_to_action(np.asarray(ids, dtype=np.int64) - self.action_offset)

    # -- (de)serialisation -----------------------------------------------------------
    def to_json(self) -> str:
        return self._tok.to_str()

    @classmethod
    def from_json(cls, s: str) -> "ProjectTokenizer":
        from tokenizers import Tokenizer
        return cls(_tok=Tokenizer.from_str(s))

    def __eq__(self, other) -> bool:
        return isinstance(other, ProjectTokenizer) and json.loads(self.to_json()) == json.loads(other.to_json())


def build_tokenizer(suites: Sequence[str] = LIBERO_SUITES) -> ProjectTokenizer:
    """The project tokenizer from the instructions of the LIBERO suites."""
    return ProjectTokenizer(libero_instructions(suites))
