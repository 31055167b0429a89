"""Project tokenizer: text round trip, action-bin layout and round trip, JSON round trip."""
import numpy as np
import pytest

from earlywarn.policies.minivla.tokenizer import (N_BINS, PROMPT_TEMPLATE, ProjectTokenizer, action_to_bins,
                                 bins_to_action)

INSTR = ["put both the alphabet soup and the tomato sauce in the basket",
         "turn on the stove and put the moka pot on it",
         "put the black bowl in the bottom drawer of the cabinet and close it"]


@pytest.fixture(scope="module")
def tok():
    return ProjectTokenizer(INSTR)


def test_text_round_trip(tok):
    for s in INSTR:
        ids = tok.encode(s)
        assert all(4 <= i < tok.action_offset for i in ids)
        assert tok.decode(ids) == s


def test_unknown_word_maps_to_unk(tok):
    assert tok.encode("put the zebra")[2] == 1


def test_prompt_starts_with_bos_and_contains_instruction(tok):
    ids = tok.prompt_ids(INSTR[1])
    assert ids[0] == 2
    assert tok.decode(ids) == tok.decode(tok.encode(PROMPT_TEMPLATE.format(instruction=INSTR[1])))
    assert "moka pot" in tok.decode(ids)


def test_action_tokens_are_last_256_ids(tok):
    assert tok.action_offset == tok.vocab_size - N_BINS
    ids = tok.action_to_token_ids(np.array([-1.0, 1.0, 0.0]))
    assert ids.tolist() == [tok.vocab_size - 256, tok.vocab_size - 1, tok.vocab_size - 128]


def test_action_binning_round_trip():
    x = np.random.default_rng(0).uniform(-1, 1, size=(1000, 7))
    back = bins_to_action(action_to_bins(x))
    assert np.abs(back - x).max() <= 1.0 / N_BINS + 1e-12
    centres = bins_to_action(np.arange(N_BINS))
    assert (action_to_bins(centres) == np.arange(N_BINS)).all()
    assert action_to_bins(np.array([-5.0, 5.0])).tolist() == [0, 255]


def test_token_round_trip(tok):
    x = np.random.default_rng(1).uniform(-1, 1, size=(50, 7))
    back = tok.token_ids_to_action(tok.action_to_token_ids(x))
    assert np.abs(back - x).max() <= 1.0 / N_BINS + 1e-12


def test_json_round_trip(tok):
    t2 = ProjectTokenizer.from_json(tok.to_json())
    assert t2 == tok and t2.vocab_size == tok.vocab_size
    assert t2.prompt_ids(INSTR[0]) == tok.prompt_ids(INSTR[0])
