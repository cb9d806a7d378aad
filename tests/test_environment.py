"""diffphong.environment.flag: the words every on/off switch accepts, and the error."""

import pytest

from diffphong.environment import OFF, ON, flag
from diffphong.errors import DiffphongError

NAME = "DIFFPHONG_TEST_SWITCH"


@pytest.mark.parametrize("default", [True, False])
def test_unset_or_empty_is_the_default(monkeypatch, default):
    monkeypatch.delenv(NAME, raising=False)
    assert flag(NAME, default) is default
    monkeypatch.setenv(NAME, "  ")
    assert flag(NAME, default) is default


@pytest.mark.parametrize("word", ["1", "on", "ON", " True ", "yes", "Yes"])
def test_on_words(monkeypatch, word):
    monkeypatch.setenv(NAME, word)
    assert flag(NAME, False) is True


@pytest.mark.parametrize("word", ["0", "off", "OFF", " false ", "no", "No"])
def test_off_words(monkeypatch, word):
    monkeypatch.setenv(NAME, word)
    assert flag(NAME, True) is False


def test_the_word_lists_are_disjoint_and_lower_case():
    assert not set(ON) & set(OFF)
    assert all(w == w.strip().lower() for w in ON + OFF)


@pytest.mark.parametrize("word", ["2", "maybe", "enabled", "-1", "o n"])
def test_other_words_are_an_error_naming_the_variable(monkeypatch, word):
    monkeypatch.setenv(NAME, word)
    with pytest.raises(DiffphongError, match=f"{NAME}={word!r}: not an on/off switch"):
        flag(NAME, True)
