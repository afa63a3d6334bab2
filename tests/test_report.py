"""`fit.html`'s correlation table: strong correlations between two parameters stand out,
a parameter's correlation with itself (1 by definition) does not."""

from mole_jax._calibrate._report import _HIGHLIGHT, _correlation


def test_only_off_diagonal_strong_correlations_are_highlighted():
    strong = (1 + _HIGHLIGHT) / 2
    doc = {
        "correlation": {
            "parameters": ["a", "b", "c"],
            "matrix": [[1.0, strong, 0.1], [strong, 1.0, None], [0.1, None, 1.0]],
        }
    }
    page = _correlation(doc)
    assert page.count("font-weight:bold") == 2  # (a, b) and (b, a)
    assert page.count("<span") == 4  # the four off-diagonal numbers
    assert page.count("+1.000") == 3 and page.count("&mdash;") == 2


def test_the_page_says_when_profiles_are_still_to_come():
    from mole_jax._calibrate._report import _pending

    assert _pending({"profiles_pending": []}) == ""
    note = _pending({"profiles_pending": ["control.kp[1]", "damping.cx"]})
    assert "<code>control.kp[1]</code>, <code>damping.cx</code>" in note
    assert "still being computed" in note
