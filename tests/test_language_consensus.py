"""The median answer of sampled answers: its trajectory, and what it keeps of the first answer."""

from __future__ import annotations

import numpy as np

from gptdriver.language import formatting
from gptdriver.language.consensus import median_answer, median_trajectory
from gptdriver.language.parser import parse_output

REASONING = (
    "Thoughts:\n - Notable Objects from Perception: None\n"
    "   Potential Effects from Prediction: None\nMeta Action: STOP\n"
)


def answer(trajectory, reasoning=REASONING):
    return f"{reasoning}Trajectory:\n{formatting.point_list(trajectory)}"


def straight(speed, drift=0.0):
    times = 0.5 * np.arange(1, 7)
    return np.column_stack([drift * times, speed * times])


def test_the_median_ignores_an_outlier_the_mean_would_follow():
    samples = [straight(8.0), straight(8.4), straight(30.0), straight(8.2, drift=0.2)]
    median = median_trajectory(samples)
    np.testing.assert_allclose(median[:, 1], 8.3 * 0.5 * np.arange(1, 7))
    np.testing.assert_allclose(median[:, 0], 0.0)
    assert np.all(np.mean(samples, axis=0)[:, 1] > median[:, 1] + 1.0)


def test_median_answer_keeps_the_first_reasoning_and_skips_broken_samples():
    texts = [
        answer(straight(8.0)),
        "Meta Action: STOP\nTrajectory:\n[(1.00,2.00)]",
        answer(straight(9.0)),
        answer(straight(10.0), "other"),
    ]
    combined = median_answer(texts)
    assert combined.startswith(REASONING + "Trajectory:\n")
    parsed = parse_output(combined, strict=True)
    np.testing.assert_allclose(parsed.trajectory, np.round(straight(9.0), 2))
    assert parsed.meta_action == "STOP"


def test_median_answer_of_trajectory_only_answers_stays_trajectory_only():
    texts = [formatting.point_list(straight(s)) for s in (4.0, 6.0, 5.0)]
    combined = median_answer(texts)
    assert combined == formatting.point_list(straight(5.0))


def test_when_no_sample_parses_the_first_answer_comes_back_to_fail_honestly():
    texts = ["Trajectory:\n[(1.00,2.00)]", "no list at all"]
    assert median_answer(texts) == texts[0]
    assert not parse_output(median_answer(texts)).ok
