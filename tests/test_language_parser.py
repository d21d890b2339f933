"""The output parser: strict and tolerant formats, failure codes, fuzzing and round trips."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gptdriver.language.formatting import ROUNDING_ERROR_M
from gptdriver.language.parser import FAILURES, parse_output
from gptdriver.language.prompts import PromptEncoder
from gptdriver.language.reasoning import assistant_message
from gptdriver.testing import make_frame

TRAJECTORY = "[(0.00,4.80), (-0.10,9.30), (-0.25,13.50), (-0.40,17.40), (-0.60,21.00), (-0.90,24.30)]"
EXPECTED = np.array([[0.0, 4.8], [-0.1, 9.3], [-0.25, 13.5], [-0.4, 17.4], [-0.6, 21.0], [-0.9, 24.3]])
REASONED = (
    "Thoughts:\n"
    " - Notable Objects from Perception: car at (0.50,12.00)\n"
    "   Potential Effects from Prediction: within the safe zone of the ego-vehicle at the 1.5-second timestep\n"
    " - Notable Objects from Perception: adult at (-3.00,6.00)\n"
    "   Potential Effects from Prediction: within the safe zone of the ego-vehicle at the 0.0-second timestep\n"
    "Meta Action: MOVE FORWARD WITH A DECELERATION\n"
    "Trajectory:\n" + TRAJECTORY
)


@pytest.mark.parametrize("strict", [True, False])
@pytest.mark.parametrize(
    "text",
    [REASONED, TRAJECTORY, "Trajectory:\n" + TRAJECTORY, "Thoughts: [a list here too]\nTrajectory:\n" + TRAJECTORY],
)
def test_exact_format_parses_in_both_modes(text, strict):
    result = parse_output(text, strict=strict)
    assert result.failure is None and result.ok
    np.testing.assert_allclose(result.trajectory, EXPECTED)
    assert result.trajectory.shape == (6, 2)


def test_reasoning_fields_are_read():
    result = parse_output(REASONED)
    assert result.meta_action == "MOVE FORWARD WITH A DECELERATION"
    assert result.notable_objects == ["car at (0.50,12.00)", "adult at (-3.00,6.00)"]
    none = parse_output(
        "Thoughts:\n - Notable Objects from Perception: None\n   Potential Effects from Prediction: None\n"
        "Meta Action: STOP\nTrajectory:\n" + TRAJECTORY
    )
    assert (none.notable_objects, none.meta_action) == ([], "STOP")


@pytest.mark.parametrize(
    "text",
    [
        "Trajectory:\n[ (0.0, 4.8), (-0.1 ,9.3),(-0.25,13.5), (-0.4,17.4), (-0.6,21.0), (-0.9,24.3) ]",
        "Meta Action: MOVE FORWARD\n" + TRAJECTORY.replace("4.80", "4.8000001"),  # no header, more decimals
        "Trajectory: " + TRAJECTORY + "\nI hope this helps!",  # text after the list
        "trajectory :\n\n" + TRAJECTORY + "\n",
        TRAJECTORY.replace("(0.00,", "(+0.00,").replace("24.30", "2.43e1"),
    ],
)
def test_tolerant_mode_accepts_near_misses_that_strict_rejects(text):
    tolerant = parse_output(text)
    assert tolerant.failure is None
    np.testing.assert_allclose(tolerant.trajectory, EXPECTED, atol=1e-6)
    strict = parse_output(text, strict=True)
    assert (strict.trajectory, strict.failure) == (None, "bad_format")


@pytest.mark.parametrize(
    "text, failure",
    [
        ("", "no_list"),
        ("I would rather not drive today.", "no_list"),
        ("Trajectory:\n(0.00,4.80), (0.10,9.30)", "no_list"),
        ("Trajectory:\n[(0.00,4.80), (0.10,9.30)", "no_list"),
        ("[(0.00,4.80), (0.10,9.30)]", "wrong_count"),
        (TRAJECTORY.replace("]", ", (1.00,30.00)]"), "wrong_count"),
        ("[]", "wrong_count"),
        (TRAJECTORY.replace("(0.00,4.80)", "(0.00,4.80,1.00)"), "wrong_count"),
        (TRAJECTORY.replace("4.80", "four"), "not_a_number"),
        (TRAJECTORY.replace("4.80", ""), "not_a_number"),
        (TRAJECTORY.replace("4.80", "4.8.0"), "not_a_number"),
        (TRAJECTORY.replace("4.80", "NaN"), "non_finite"),
        (TRAJECTORY.replace("4.80", "-inf"), "non_finite"),
        (TRAJECTORY.replace("4.80", "1e999"), "non_finite"),
        (TRAJECTORY.replace("24.30", "240.30"), "absurd_magnitude"),
        (TRAJECTORY.replace("-0.90", "-100.01"), "absurd_magnitude"),
    ],
)
@pytest.mark.parametrize("strict", [True, False])
def test_failures_have_reason_codes(text, failure, strict):
    result = parse_output(text, strict=strict)
    assert result.trajectory is None
    assert result.failure == failure
    assert result.detail


@pytest.mark.parametrize("value", [None, 42, b"[(0,0)]", ["[(0.00,1.00)]"]])
def test_non_text_input_fails_without_raising(value):
    assert parse_output(value).failure == "not_text"


@settings(max_examples=400, deadline=None)
@given(st.text(), st.booleans())
def test_parser_never_raises_on_arbitrary_text(text, strict):
    result = parse_output(text, strict=strict)
    assert (result.trajectory is None) == (result.failure in FAILURES)
    if result.trajectory is not None:
        assert result.trajectory.shape == (6, 2) and np.all(np.isfinite(result.trajectory))


_POINT_TEXT = st.tuples(
    st.sampled_from(["", " ", "  "]), st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=4))
)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(_POINT_TEXT, _POINT_TEXT), max_size=8), st.text(max_size=20), st.booleans())
def test_parser_never_raises_on_list_like_text(points, tail, strict):
    body = ", ".join(f"({a[0]}{a[1]},{b[0]}{b[1]})" for a, b in points)
    result = parse_output(f"Trajectory:\n[{body}]{tail}", strict=strict)
    assert (result.trajectory is None) == (result.failure is not None)


_COORDINATE = st.floats(min_value=-99.0, max_value=99.0, allow_nan=False)


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(_COORDINATE, _COORDINATE), min_size=6, max_size=6), st.booleans())
def test_prompt_target_parse_round_trip(points, reasoning):
    future = np.array(points)
    frame = make_frame(future=future, objects=[{"xy": (0.5, 10.0)}])
    PromptEncoder().user_message(frame.observation)  # the prompt of the same frame encodes too
    target = assistant_message(frame, reasoning=reasoning)
    for strict in (True, False):
        result = parse_output(target, strict=strict)
        assert result.failure is None, (target, result.detail)
        assert np.max(np.abs(result.trajectory - future)) <= ROUNDING_ERROR_M + 1e-9
        if reasoning:
            assert result.meta_action is not None
